"""Process lifecycle shared by the bus and every node process (DESIGN.md rule 6, launch rules).

- SIGINT/SIGTERM set a stop flag; the main loop finishes the item at hand and exits cleanly.
  A second signal exits at once, and so does the first while the process is still starting
  (``setup()`` loading models or opening devices has no work to finish; call ``serving()`` once
  the main loop is about to run).
- A node notices a dead parent (the launcher was SIGKILLed): Linux ``PR_SET_PDEATHSIG`` delivers
  SIGTERM, and a watchdog thread polls ``os.getppid()`` as a fallback; if the process has not
  stopped 5 s after the parent died it exits hard. So no orphan keeps running.
- Readiness is reported by writing ``ready`` to a pipe the launcher passed (``ready_fd``).
"""
from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading
import time

PR_SET_PDEATHSIG = 1


class Lifecycle:
    def __init__(self, parent_pid: int | None = None, grace_s: float = 5.0):
        self.stop = threading.Event()
        self.parent_pid = parent_pid
        self.grace_s = grace_s
        self._signals = 0
        self._starting = True

    def serving(self) -> None:
        """Setup is over: from now on a signal asks the main loop to stop cleanly."""
        self._starting = False

    def install(self) -> "Lifecycle":
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._on_signal)
        if self.parent_pid:
            try:
                libc = ctypes.CDLL("libc.so.6", use_errno=True)
                libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
            except OSError:
                pass
            if os.getppid() != self.parent_pid:   # parent died before prctl took effect
                self.stop.set()
            threading.Thread(target=self._watch_parent, name="parent-watch", daemon=True).start()
        return self

    def _on_signal(self, signum, frame):
        self._signals += 1
        self.stop.set()
        if self._signals >= 2 or self._starting:
            os._exit(128 + signum)

    def parent_alive(self) -> bool:
        return not self.parent_pid or os.getppid() == self.parent_pid

    def _watch_parent(self):
        while True:
            time.sleep(0.25)
            if not self.parent_alive():
                self.stop.set()
                deadline = time.time() + self.grace_s
                while time.time() < deadline:
                    time.sleep(0.1)
                os._exit(1)

    @staticmethod
    def signal_ready(fd: int | None) -> None:
        if fd is None or fd < 0:
            return
        try:
            os.write(fd, b"ready\n")
            os.close(fd)
        except OSError:
            pass


def pid_alive(pid: int) -> bool:
    """True while process ``pid`` runs (a zombie, exited but not yet reaped, counts as gone)."""
    import psutil

    try:
        return psutil.Process(pid).status() not in (psutil.STATUS_ZOMBIE, psutil.STATUS_DEAD)
    except psutil.NoSuchProcess:
        return False
    except psutil.AccessDenied:
        return True


def fail(message: str, code: int = 1) -> None:
    """A one-line error on stderr and exit (setup failures of a node process)."""
    sys.stderr.write(message.rstrip() + "\n")
    sys.stderr.flush()
    os._exit(code)


def rotate_log(path, max_bytes: int, keep: int) -> bool:
    """Rotate a node's log by size (``logging.handlers.RotatingFileHandler``'s naming: LOG.1 newest).

    The node holds LOG open for appending (O_APPEND), so the current content is copied to LOG.1 and
    LOG is truncated in place; lines written between the copy and the truncation (microseconds)
    are lost — the price of a node that never reopens its log."""
    import shutil
    from pathlib import Path

    path = Path(path)
    try:
        if path.stat().st_size <= max_bytes:
            return False
        for i in range(keep - 1, 0, -1):
            older = path.with_name(f"{path.name}.{i}")
            if older.exists():
                os.replace(older, path.with_name(f"{path.name}.{i + 1}"))
        shutil.copyfile(path, path.with_name(f"{path.name}.1"))
        os.truncate(path, 0)
        return True
    except OSError:       # a full disk: keep the log as it is, try again later
        return False
