"""The launcher: a YAML launch file -> one supervised process per node (DESIGN.md "Launch files").

Launch file::

    station:
      name: replay                 # run directory /tmp/avatarbooth-$UID/<name> unless run_dir is given
      run_dir: null
      out: out                     # avatars (OUT/<capture_id>/avatar.glb ...), relative to the cwd
      store: captures              # capture store + catalogue.sqlite
      capture_deadline_s: 120
      logs: {max_mb: 10, keep: 3}  # each node's log RUN/logs/NAME.R.log rotates by size (LOG.1 .. LOG.keep)
      threads_per_node: 1          # OpenCV/BLAS/OpenMP pool size in each node process; 0 = the libraries' default
    bus: {queue_bytes: 268435456, heartbeat_s: 1.0, liveness: 3, join_deadline_s: 60, max_attempts: 3,
          journal: {dir: null, segment_mb: 64}}   # journal: OUT/.bus-journal by default; false = none
    endpoints: {}                  # optional: work/hb/ctl/pub/coordinator -> ipc:// or tcp://127.0.0.1:PORT
    nodes:
      - name: dslr_trigger
        impl: player               # a word of IMPLS[name], or ``module: package.module:Class``
        replicas: 1
        restart: on-failure        # always | on-failure | never
        timeout_s: 30              # optional health kill: a process() running longer exits the replica
        params: {...}              # strings may use ${out}, ${store}, ${run}
        ready_timeout_s: 120

Before any process starts, the device nodes' setup checks run in the launcher
(``avatarbooth.devices.preflight``), so a station with devices missing fails at once naming each
one. The bus starts first; then every node process (``python -m avatarbooth.runtime.worker``), each
reporting ready over a pipe after ``setup()`` and registration. A node that exits is restarted by
its policy with exponential backoff. SIGINT/SIGTERM stop everything: SIGTERM to all, SIGKILL to
whatever is left after ``stop_grace_s`` (3 s), so the station is gone within 5 s. Node processes
also exit on their own when the launcher dies (PR_SET_PDEATHSIG + a getppid watchdog).
``RUN/station.json`` lists every process (name, replica, pid, state, restarts) for
``avatarbooth bus nodes``.
"""
from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path
from avatarbooth.runtime.lifecycle import pid_alive, rotate_log

from avatarbooth.launch.launchfile import (
    LaunchError, Station, journal_spec,
)


#: the variables by which OpenCV (its parallel_for pool), OpenBLAS and OpenMP size their thread pools
THREAD_VARIABLES = ("OPENCV_FOR_THREADS_NUM", "OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def thread_limits(threads_per_node: int) -> dict[str, str]:
    """Environment for a node process: each library's pool sized to ``threads_per_node`` (0: left
    alone), except where the operator's environment already sets the variable.

    The station's parallelism is across processes (one per node, subjects pipelined through them),
    so on a saturated station every core already has a process to run; a library pool inside a node
    then only adds threads that wait for each other on a busy core (OpenCV's resize in the gender
    chip spent most of its wall time so). Measured with `bench station` on 2 cores, one sitting: 199 -> 246
    captures per minute, the one-in-flight latency unchanged (docs/perf.md, fourth round)."""
    if threads_per_node <= 0:
        return {}
    return {k: str(threads_per_node) for k in THREAD_VARIABLES if k not in os.environ}


class Proc:
    """One supervised process (the bus or one replica of a node)."""

    def __init__(self, name, replica, argv_spec, restart="on-failure", max_restarts=10, ready_timeout_s=120.0, env=None):
        self.name = name
        self.replica = replica
        self.spec = argv_spec
        self.restart = restart
        self.max_restarts = max_restarts
        self.ready_timeout_s = ready_timeout_s
        self.env = env or {}
        self.popen: subprocess.Popen | None = None
        self.ready_r: int | None = None
        self.state = "stopped"
        self.restarts = 0
        self.failures = 0          # consecutive quick exits: sets the backoff, reset after a long run
        self.restart_at = 0.0
        self.started_at = 0.0
        self.exit_code = None
        self.log_path: Path | None = None

    @property
    def pid(self):
        return self.popen.pid if self.popen else None

    def to_dict(self):
        return {"name": self.name, "replica": self.replica, "pid": self.pid, "state": self.state,
                "restarts": self.restarts, "exit_code": self.exit_code, "log": str(self.log_path or ""),
                "node": self.spec.get("node", "bus"), "started_at": self.started_at}


class Launcher:
    def __init__(self, station: Station, *, log=None, quiet=False):
        self.station = station
        self.procs: list[Proc] = []
        self.stopping = False
        self.quiet = quiet
        self._log = log or (lambda m: None if quiet else sys.stderr.write(f"[launch] {m}\n"))
        self.state_path = station.run_dir / "station.json"
        self.logs_checked_at = 0.0

    def log(self, m):
        self._log(m)

    # ------------------------------------------------------------------ start
    def _classes(self) -> list:
        """The Node class of every node of the station, in launch-file order."""
        from avatarbooth.runtime.worker import resolve_node_class

        classes = []
        for nd in self.station.nodes:
            try:
                classes.append(resolve_node_class(nd.target))
            except ImportError as exc:
                raise LaunchError(f"{self.station.path}: node {nd.name}: {exc}") from None
        return classes

    def _groups(self, classes):
        return [{"name": nd.name, "inputs": list(cls.inputs), "join": getattr(cls, "join", True),
                 "window": nd.window, "join_deadline_s": cls.join_deadline_s}
                for nd, cls in zip(self.station.nodes, classes)]

    def _preflight(self, classes) -> None:
        """Fail before any process starts when a device node's device is missing, naming every one."""
        from avatarbooth.devices.preflight import device_problems

        problems = device_problems([(cls, nd.params) for nd, cls in zip(self.station.nodes, classes) if not nd.remote])
        if problems:
            raise LaunchError(f"{self.station.path}: {len(problems)} device node(s) cannot start, nothing was started:\n  - "
                              + "\n  - ".join(problems))

    def start(self) -> None:
        st = self.station
        st.run_dir.mkdir(parents=True, exist_ok=True)
        (st.run_dir / "logs").mkdir(exist_ok=True)
        self._check_not_running()
        classes = self._classes()
        self._preflight(classes)
        for ep in st.endpoints.values():
            if ep.startswith("ipc://"):
                try:
                    os.unlink(ep[6:])
                except FileNotFoundError:
                    pass
        st.out.mkdir(parents=True, exist_ok=True)
        st.store.mkdir(parents=True, exist_ok=True)
        groups = self._groups(classes)
        b = st.bus
        bus_spec = {"endpoints": st.endpoints, "queue_bytes": int(b.get("queue_bytes", 256 << 20)),
                    "heartbeat_s": float(b.get("heartbeat_s", 1.0)), "liveness": int(b.get("liveness", 3)),
                    "join_deadline_s": float(b.get("join_deadline_s", 60.0)), "max_attempts": int(b.get("max_attempts", 3)),
                    "groups": groups, "node": "bus", "curve": st.curve, "journal": journal_spec(st)}
        if not st.attach:   # attached: the bus (and the nodes marked remote in its file) run on the bus host
            bus = Proc("bus", 0, bus_spec, restart="always", max_restarts=5, ready_timeout_s=20.0)
            self.procs.append(bus)
            self._spawn(bus)
            self._wait_ready([bus])
        nodes = []
        for nd in st.nodes:
            if nd.remote:       # started by the launcher of its own host; the bus queues its inputs meanwhile
                continue
            for r in range(nd.replicas):
                spec = {"node": nd.target, "name": nd.name, "group": nd.name, "replica": r, "params": nd.params,
                        "endpoints": st.endpoints, "heartbeat_s": bus_spec["heartbeat_s"], "window": nd.window,
                        "timeout_s": nd.timeout_s,
                        "curve": st.curve}
                nodes.append(Proc(nd.name, r, spec, nd.restart, nd.max_restarts, nd.ready_timeout_s, nd.env))
        self.procs.extend(nodes)
        for p in nodes:
            self._spawn(p)
        self._wait_ready(nodes)
        self.write_state()
        self.log(f"station {st.name} up: {len(self.procs)} processes, run dir {st.run_dir}, logs in {st.run_dir / 'logs'}")

    def _check_not_running(self):
        if self.state_path.is_file():
            try:
                prev = json.loads(self.state_path.read_text())
                pid = int(prev.get("launcher_pid", 0))
                if pid and pid != os.getpid() and pid_alive(pid):
                    raise LaunchError(f"a station is already running in {self.station.run_dir} (launcher pid {pid}); "
                                      f"stop it (Ctrl-C) or use another --run directory")
            except (ValueError, OSError):
                pass

    def _spawn(self, p: Proc) -> None:
        r, w = os.pipe()
        spec = dict(p.spec, ready_fd=w, parent_pid=os.getpid())
        module = "avatarbooth.runtime.bus" if p.name == "bus" else "avatarbooth.runtime.worker"
        p.log_path = self.station.run_dir / "logs" / f"{p.name}.{p.replica}.log"
        logf = open(p.log_path, "ab")
        env = dict(os.environ, PYTHONUNBUFFERED="1", **thread_limits(self.station.threads_per_node), **p.env)
        p.popen = subprocess.Popen([sys.executable, "-m", module, json.dumps(spec)], stdin=subprocess.DEVNULL,
                                   stdout=logf, stderr=subprocess.STDOUT, pass_fds=(w,), env=env, close_fds=True,
                                   process_group=0)   # own group: a terminal's Ctrl-C reaches the launcher only,
                                                      # which then stops each node once, in order
        logf.close()
        os.close(w)
        os.set_blocking(r, False)
        p.ready_r = r
        p.state = "starting"
        p.started_at = time.time()
        p.exit_code = None

    def _wait_ready(self, procs: list[Proc]) -> None:
        pending = {p.ready_r: p for p in procs if p.ready_r is not None}
        deadline = {p.ready_r: time.time() + p.ready_timeout_s for p in procs}
        while pending and not self.stopping:
            ready, _, _ = select.select(list(pending), [], [], 0.1)
            for fd in ready:
                p = pending[fd]
                try:
                    data = os.read(fd, 64)
                except BlockingIOError:
                    continue
                os.close(fd)
                p.ready_r = None
                del pending[fd]
                if data.startswith(b"ready"):
                    p.state = "ready"
                else:
                    raise LaunchError(self._died_all(p, pending.values()))
            for fd, p in list(pending.items()):
                if p.popen.poll() is not None:
                    raise LaunchError(self._died_all(p, pending.values()))
                if time.time() > deadline[fd]:
                    raise LaunchError(f"{p.name}[{p.replica}] did not report ready within {p.ready_timeout_s:.0f} s; "
                                      f"see {p.log_path}")

    def _died_all(self, first: Proc, pending) -> str:
        """``first`` died before it was ready: its reason, and that of any other process already gone."""
        others = [q for q in pending if q is not first and q.popen.poll() is not None]
        return "\n".join(self._died(q) for q in [first, *others])

    def _died(self, p: Proc) -> str:
        p.popen.wait(timeout=5)
        tail = ""
        try:
            lines = p.log_path.read_text(errors="replace").strip().splitlines()
            tail = lines[-1] if lines else ""
        except OSError:
            pass
        return f"{p.name}[{p.replica}] exited with code {p.popen.returncode} before it was ready: {tail} (log: {p.log_path})"

    # ------------------------------------------------------------------ supervise
    def poll(self) -> None:
        """One supervision step: notice exits, restart by policy, collect late ready signals."""
        now = time.time()
        changed = False
        for p in self.procs:
            if p.ready_r is not None:
                try:
                    data = os.read(p.ready_r, 64)
                    if data:
                        os.close(p.ready_r)
                        p.ready_r = None
                        p.state = "ready" if data.startswith(b"ready") else p.state
                        changed = True
                except BlockingIOError:
                    pass
            if p.state in ("ready", "starting") and p.popen is not None and p.popen.poll() is not None:
                p.exit_code = p.popen.returncode
                if p.ready_r is not None:
                    os.close(p.ready_r)
                    p.ready_r = None
                crashed = p.exit_code != 0
                policy_restart = p.restart == "always" or (p.restart == "on-failure" and crashed)
                if now - p.started_at > 60.0:
                    p.failures = 0       # it ran a good while: a fresh crash, not a crash loop
                if policy_restart and p.failures < p.max_restarts and not self.stopping:
                    delay = min(0.25 * (2 ** p.failures), 10.0)
                    p.failures += 1
                    p.state, p.restart_at = "restarting", now + delay
                    self.log(f"{p.name}[{p.replica}] exited ({p.exit_code}); restarting in {delay:.2f} s")
                else:
                    p.state = "failed" if crashed else "exited"
                    self.log(f"{p.name}[{p.replica}] exited ({p.exit_code}); not restarted (policy {p.restart})")
                changed = True
            elif p.state == "restarting" and now >= p.restart_at and not self.stopping:
                p.restarts += 1
                self._spawn(p)
                changed = True
        if changed:
            self.write_state()
        if now - self.logs_checked_at > 1.0:
            self.logs_checked_at = now
            for p in self.procs:
                if p.log_path is not None:
                    rotate_log(p.log_path, self.station.log_max_bytes, self.station.log_keep)

    def write_state(self) -> None:
        st = self.station
        state = {"station": st.name, "launch_file": str(st.path), "launcher_pid": os.getpid(), "run_dir": str(st.run_dir),
                 "endpoints": st.endpoints, "curve": st.curve, "out": str(st.out), "store": str(st.store), "updated_at": time.time(),
                 "processes": [p.to_dict() for p in self.procs]}
        tmp = self.state_path.with_name(f".station.json.tmp{os.getpid()}")
        tmp.write_text(json.dumps(state, indent=2))
        os.replace(tmp, self.state_path)

    # ------------------------------------------------------------------ stop
    def stop(self, grace_s: float = 3.0) -> None:
        """SIGTERM every process, SIGKILL what is left after ``grace_s``; reap all."""
        self.stopping = True
        alive = [p for p in self.procs if p.popen is not None and p.popen.poll() is None]
        for p in alive:
            try:
                p.popen.send_signal(signal.SIGTERM)
            except ProcessLookupError:
                pass
        deadline = time.time() + grace_s
        while time.time() < deadline and any(p.popen.poll() is None for p in alive):
            time.sleep(0.05)
        for p in alive:
            if p.popen.poll() is None:
                self.log(f"{p.name}[{p.replica}] did not stop within {grace_s:.0f} s; killing it")
                p.popen.kill()
        for p in self.procs:
            if p.popen is not None:
                try:
                    p.popen.wait(timeout=1.0)
                except subprocess.TimeoutExpired:
                    pass
                p.state = "stopped"
            if p.ready_r is not None:
                try:
                    os.close(p.ready_r)
                except OSError:
                    pass
                p.ready_r = None
        try:
            self.state_path.unlink()
        except FileNotFoundError:
            pass
        for ep in self.station.endpoints.values():
            if ep.startswith("ipc://"):
                try:
                    os.unlink(ep[6:])
                except (FileNotFoundError, IsADirectoryError):
                    pass


def run_station(station: Station, *, until=None, quiet: bool = False, poll_s: float = 0.1,
                stop_grace_s: float = 3.0) -> int:
    """Start, supervise until SIGINT/SIGTERM (or until ``until(launcher)`` returns a code), stop
    (SIGKILL to what still runs ``stop_grace_s`` after SIGTERM)."""
    launcher = Launcher(station, quiet=quiet)
    stop = {"flag": False}

    def on_signal(signum, frame):
        stop["flag"] = True
        launcher.stopping = True

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    code = 0
    try:
        try:
            launcher.start()
        except LaunchError as exc:
            if not stop["flag"]:
                sys.stderr.write(f"launch: {exc}\n")
                code = 1
        if code == 0 and not stop["flag"]:
            while not stop["flag"]:
                launcher.poll()
                if until is not None:
                    result = until(launcher)
                    if result is not None:
                        code = int(result)
                        break
                time.sleep(poll_s)
            else:
                code = 130 if until is not None else 0
    finally:
        launcher.stop(grace_s=stop_grace_s)
        for s, h in old.items():
            signal.signal(s, h)
    return code
