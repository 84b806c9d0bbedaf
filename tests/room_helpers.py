"""Helpers of the room's tests: exported avatars and speech WAVs for fake microphones."""
from __future__ import annotations

import shutil
import subprocess
import wave
from pathlib import Path


def export_avatars(out: Path, ids: list[str], *, seed: int = 0, helmet: bool = True,
                   hair: dict | None = None) -> list[dict]:
    """Export real avatars (the real rig, demo weights) into ``out``, with the helmet or with the
    bare head's hair (``hair``: the photo's measurements), eyebrows and eyelashes; returns
    their sidecars."""
    from avatarbooth.nodes.exporter.commands import _demo_inputs
    from avatarbooth.nodes.exporter.export import export_avatar_full, get_template
    from avatarbooth.rig import load_rig

    rig = load_rig()
    tpl = get_template(rig)
    res = []
    for i, cid in enumerate(ids):
        w, v, tex = _demo_inputs(rig, seed + i)
        r = export_avatar_full(rig, cid, w, v, 1.62 + 0.05 * i, 59.0 + 2.5 * i, tex, out, template=tpl,
                               extras={"subject": f"Visitor {cid}"}, helmet=helmet, hair=hair)
        res.append(r)
    return res


def speech_wav(path: Path, text: str, silence_s: float) -> tuple[float, float]:
    """``text`` spoken by espeak-ng, then ``silence_s`` of silence, as a mono 16-bit WAV at ``path``
    (Chromium's fake microphone loops it); returns (speech seconds, total seconds)."""
    exe = shutil.which("espeak-ng")
    if exe is None:
        raise RuntimeError("espeak-ng is not installed: apt-get install espeak-ng (tools/setup.sh does it)")
    raw = path.with_suffix(".speech.wav")
    subprocess.run([exe, "-s", "150", "-w", str(raw), text], check=True, timeout=30)
    with wave.open(str(raw)) as w:
        params, frames = w.getparams(), w.readframes(w.getnframes())
    rate = params.framerate
    pad = b"\0" * (int(silence_s * rate) * params.sampwidth * params.nchannels)
    with wave.open(str(path), "wb") as w:
        w.setparams(params)
        w.writeframes(frames + pad)
    speech = len(frames) / (rate * params.sampwidth * params.nchannels)
    return speech, speech + silence_s
