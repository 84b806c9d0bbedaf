"""The VR room end to end in headless Chromium (paper §6.2): two visitors' pages, each its own
browser with a fake microphone playing an espeak-ng sentence and a pause, WebXR emulated by iwer.

The Room node runs for real (its uvicorn server in this process, AvatarReady through the node's
``process`` on the wire codec); nodes/room/browser_drive.mjs drives the pages. Checked: every
avatar of the folder loads on both pages; an avatar exported while they are open is listed on
both and stands there — drawn in a frame — within 2 s of its export (the push itself timed by a
Python client of the room's WebSocket, each page's load stages printed); B sees A's mouth visemes
above 0.2 while A speaks and below 0.05 in A's pause; A's emulated headset turning 45° turns A's
avatar's head on B, and A's right controller rolling 70° turns A's avatar's right hand on B.
Screenshots go to out/room/ (git-ignored).
"""
from __future__ import annotations

import json
import math
import os
import selectors
import subprocess
import time
from pathlib import Path

import pytest

from avatarbooth.gltf.browser import browser_available

from .room_helpers import export_avatars, speech_wav

ok, why = browser_available()
pytestmark = [pytest.mark.browser, pytest.mark.slow, pytest.mark.skipif(not ok, reason=why), pytest.mark.timeout(420)]

REPO = Path(__file__).resolve().parents[1]
DRIVER = REPO / "nodes" / "room" / "browser_drive.mjs"
SHOTS = REPO / "out" / "room"


def read_json_line(proc, timeout_s: float) -> dict:
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    try:
        t_end = time.time() + timeout_s
        while True:
            left = t_end - time.time()
            if left <= 0 or not sel.select(left):
                raise TimeoutError(f"no output from the room driver within {timeout_s:.0f} s")
            line = proc.stdout.readline()
            if not line:
                raise RuntimeError(f"the room driver exited {proc.wait(5)}: {proc.stderr.read()[-3000:]}")
            msg = json.loads(line)
            if msg.get("step") == "pageerror":
                print("page error:", msg["message"])
                continue
            if msg.get("step") == "error":
                raise RuntimeError(f"room driver: {msg['message']}")
            return msg
    finally:
        sel.close()


def split_by_speech(own: list, seen: list, *, speak_level: float = 0.02, quiet_level: float = 0.003,
                    quiet_ms: float = 1200.0) -> tuple[list, list]:
    """The mouth openness in the frames B received from A, split by what A's microphone heard when
    A sent them: ``own`` [[t, level, mouth]] is A's record (made in the tick that sends the frame),
    ``seen`` [[received, sent, mouth, shown]] is B's. Speaking = A's level above ``speak_level`` at
    sending; quiet = no level above ``quiet_level`` in A's records of the ``quiet_ms`` before, and
    those records cover that time without a gap over 0.4 s (a page whose thread was held by a frame
    has no record of what it heard meanwhile; the gaps between words are shorter than ``quiet_ms``,
    headaudio's easing settles within ~0.1 s of updates)."""
    speaking, quiet = [], []
    for _, sent, mouth, _shown in seen:
        before = [(t, lvl) for t, lvl, _ in own if sent - quiet_ms <= t <= sent + 5]
        if not before:
            continue
        if before[-1][1] > speak_level:
            speaking.append(mouth)
            continue
        times = [t for t, _ in before]
        covered = times[0] <= sent - 0.8 * quiet_ms and all(b - a < 400 for a, b in zip(times, times[1:]))
        if covered and max(lvl for _, lvl in before) < quiet_level:
            quiet.append(mouth)
    return speaking, quiet


def angle_deg(a, b) -> float:
    dot = sum(x * y for x, y in zip(a, b)) / (math.hypot(*a) * math.hypot(*b))
    return math.degrees(math.acos(max(-1.0, min(1.0, dot))))


def test_two_visitors_meet_speak_and_turn(tmp_path):
    from avatarbooth.messages import AvatarReady
    from avatarbooth.nodes.room.node import Room
    from avatarbooth.web import room_code
    from avatarbooth.runtime.testing import InlineNode

    out = tmp_path / "out"
    export_avatars(out, ["visitor-a", "visitor-b"])
    wav_a, wav_b = tmp_path / "a.wav", tmp_path / "b.wav"
    speech_wav(wav_a, "Hello, I am the first visitor. Can you see my mouth move when I talk?", 5.0)
    speech_wav(wav_b, "And I am the second visitor.", 6.0)
    SHOTS.mkdir(parents=True, exist_ok=True)
    node = InlineNode(Room, params={"out": str(out), "port": 0})
    proc = None
    try:
        url = node.node.server.url
        proc = subprocess.Popen(["node", str(DRIVER), "e2e", url, str(SHOTS), str(wav_a), str(wav_b),
                                 room_code("visitor-a"), room_code("visitor-b")],
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                cwd=REPO, env={**os.environ})
        loaded = read_json_line(proc, 180)
        assert loaded["ms"] is not None, f"not every avatar loaded on both pages: {loaded}"
        assert sorted(c for c, _ in loaded["a"]) == ["visitor-a", "visitor-b"] == sorted(c for c, _ in loaded["b"])
        assert loaded["me_a"]["capture_id"] == "visitor-a" and loaded["me_b"]["capture_id"] == "visitor-b"
        assert loaded["me_a"]["firstPerson"] == "annotations"     # the VRM's own head meshes are hidden
        # the emulated headset draws its two eyes with each visitor's measured IPD (avatar.json)
        assert (loaded["ipd_a"], loaded["ipd_b"]) == (pytest.approx(0.059), pytest.approx(0.0615))
        assert read_json_line(proc, 60)["step"] == "ready"
        # a third visitor is exported while the pages are open: the exporter's files, then AvatarReady;
        # a third (Python) client of the room's WebSocket times the push itself
        from websockets.sync.client import connect

        watcher = connect(url.replace("http://", "ws://").rstrip("/") + "/ws")
        assert json.loads(watcher.recv(timeout=10))["type"] == "hello"
        (res,) = export_avatars(out, ["visitor-c"], seed=7)
        exported = time.time()
        node.run({"AvatarReady": AvatarReady(files=res.files, ipd_mm=res.sidecar["ipd_mm"], height_m=res.sidecar["height_m"],
                                             subject="Visitor C")}, capture_id="visitor-c")
        proc.stdin.write(f"exported visitor-c {exported * 1e3:.0f}\n")
        proc.stdin.flush()
        while True:
            raw = watcher.recv(timeout=5)
            if isinstance(raw, bytes):      # the visitors' pose frames, relayed to every page
                continue
            msg = json.loads(raw)
            if msg["type"] == "avatars" and "visitor-c" in {a["capture_id"] for a in msg["avatars"]}:
                break
        pushed_ms = (time.time() - exported) * 1e3
        watcher.close()
        new = read_json_line(proc, 120)
        print(f"new avatar: pushed in {pushed_ms:.0f} ms;", new)
        for page, t in zip("AB", new["timings"]):
            print(f"page {page}: the new avatar's load stages (ms after its fetch began): {t}")
        assert pushed_ms <= 2000
        # standing: the room's copy fetched, parsed, set up, pre-drawn, and a frame with it drawn by the GPU
        assert all(ms is not None for ms in new["standing_ms"]), f"the new avatar never stood on a page: {new}"
        stood_ms = max(new["standing_ms"])      # checked at the end: the other checks and screenshots first

        vis = read_json_line(proc, 90)
        (SHOTS / "visemes.json").write_text(json.dumps(vis))     # A's microphone and B's view, for people to look at
        print("mic A:", {k: v for k, v in (vis["mic_a"] or {}).items() if k != "values"})
        assert vis["mic_a"] and vis["mic_a"]["running"], f"A's microphone did not start: {vis['mic_a']}"
        speaking, quiet = split_by_speech(vis["own"], vis["seen"])
        assert speaking and quiet, f"no frames from A while it spoke and while it was quiet: {len(vis['seen'])} frames"
        peak = max(m for m in speaking)
        worst_quiet = max(m for m in quiet)
        print(f"B sees A's mouth: peak {peak:.3f} in {len(speaking)} frames sent while A spoke, "
              f"max {worst_quiet:.3f} in {len(quiet)} frames sent in A's pause; shown on B: max "
              f"{max(x or 0 for x in vis['shown']):.3f}")
        assert peak > 0.2
        assert worst_quiet < 0.05
        assert max(x or 0 for x in vis["shown"]) > 0.2      # and B's avatar of A opened its mouth

        xr = read_json_line(proc, 90)
        print("xr:", xr)
        assert xr["presenting"] is True
        turned = angle_deg(xr["before"], xr["after"])
        assert turned > 20, f"A's avatar's head turned only {turned:.1f}° on B"
        wrist = read_json_line(proc, 60)
        print(f"wrist: A's right hand on B turned {wrist['turned_deg']:.1f}° (controller rolled 70°), "
              f"seen after {wrist['seen_after_ms']} ms")
        assert wrist["step"] == "wrist" and 45 < wrist["turned_deg"] < 95, f"A's hand did not follow its controller: {wrist}"
        fps = read_json_line(proc, 60)
        print("fps:", fps["a"], fps["b"])
        assert proc.wait(60) == 0
        for name in ("room_b_speaking.png", "room_b_sees_a_turn.png", "room_b_sees_a_wrist.png", "room_a_in_xr.png"):
            assert (SHOTS / name).stat().st_size > 10_000
        assert stood_ms <= 2000, f"the new avatar stood {new['standing_ms']} ms after its export (load {os.getloadavg()})"
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
        node.node.teardown()
