"""Consumer renders of exported avatars through a capture's calibrated camera (headless Chromium).

All avatars of a run are drawn in one browser session by tools/js/likeness.mjs: the viewer's
default lighting (tools/js/lighting.mjs), the camera's K, R, t, and a window of its image so the
render lines up with the photo. An id pass replaces the materials by unlit textures: the face
material by (R = the weight of the photo's face in Eq. 1, the texture stage's I_mask;
G = 255 where the toned I_ref is skin; B = 128), the body
material by (0, G = 255 where the body texture is skin, 255); everything else (eyes, helmet)
by (0, 0, 64), the background by black.
"""
from __future__ import annotations

import json
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from avatarbooth.gltf.browser import browser_available, serve
from avatarbooth.gltf.validate import js_tools_dir

FACE_ID_BLUE, BODY_ID_BLUE, OTHER_ID_BLUE = 128, 255, 64
#: BGR skin colour of the template body texture (avatarbooth.rig.textures.SKIN) and the distance
#: (per channel, DN) within which a body-texture pixel counts as that skin
BODY_SKIN_TOLERANCE = 40.0


@dataclass
class RenderJob:
    """One avatar to render: its file, the camera (Camera) and the image window (x0, y0, w, h) in
    that camera's pixels; ``out_size`` (w, h) of the render."""

    avatar: Path
    camera: object
    window: tuple[int, int, int, int]
    out_size: tuple[int, int]


def face_id_texture(rig) -> np.ndarray:
    """(S, S, 3) uint8 RGB id texture of the face material (see the module docstring)."""
    from avatarbooth.nodes.texture_builder.plan import texture_plan

    plan = texture_plan(rig)
    weight = np.zeros((plan.size, plan.size), np.float32)   # Eq. 1's weight of the photo's face
    x0, y0, x1, y1 = plan.box
    weight[y0:y1, x0:x1] = plan.mask_box
    rgb = np.zeros((plan.size, plan.size, 3), np.uint8)
    rgb[..., 0] = np.round(np.clip(weight, 0, 1) * 255)
    # skin: where the toned I_ref is skin (its drawn features made skin; teeth, tongue, mouth
    # cavity not)
    skin = (plan.not_skin == 0) if plan.not_skin_kept is None else (plan.not_skin_kept == 0)
    rgb[..., 1] = np.where(skin, 255, 0)
    rgb[..., 2] = FACE_ID_BLUE
    return rgb


def body_id_texture(rig, skin_bgr=None) -> np.ndarray:
    """(S, S, 3) uint8 RGB id texture of the body material: G = 255 where the template body
    texture shows skin (within BODY_SKIN_TOLERANCE of ``skin_bgr``, default the rig's SKIN)."""
    import cv2

    from avatarbooth.rig.textures import SKIN

    body = cv2.imdecode(np.frombuffer(rig.body_texture_png(), np.uint8), cv2.IMREAD_COLOR)
    tone = np.asarray(SKIN if skin_bgr is None else skin_bgr, np.float32)
    skin = np.abs(body.astype(np.float32) - tone).max(-1) <= BODY_SKIN_TOLERANCE
    rgb = np.zeros(body.shape, np.uint8)
    rgb[..., 1] = np.where(skin, 255, 0)
    rgb[..., 2] = BODY_ID_BLUE
    return rgb


def _camera_json(camera) -> dict:
    return {"image_size": [int(v) for v in camera.image_size], "K": np.asarray(camera.K, float).tolist(),
            "R": np.asarray(camera.R, float).tolist(), "t": np.asarray(camera.t, float).reshape(3).tolist()}


def render_avatars(jobs: list[RenderJob], rig, out_dir: str | Path, timeout_s: float = 900.0) -> list[dict]:
    """Render every job in one Chromium session; returns per job {front, three_quarter, id: (H, W, 3)
    uint8 BGR images} or {error: str}. PNGs are kept in ``out_dir``."""
    import cv2

    ok, why = browser_available()
    if not ok:
        raise RuntimeError(f"the likeness renders need headless Chromium and the npm tools: {why}")
    tools = js_tools_dir()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="avb-likeness-") as tmp:
        root = Path(tmp)
        cv2.imwrite(str(root / "face.png"), cv2.cvtColor(face_id_texture(rig), cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(root / "body.png"), cv2.cvtColor(body_id_texture(rig), cv2.COLOR_RGB2BGR))
        served = {("ids", "face.png"): root / "face.png", ("ids", "body.png"): root / "body.png"}
        docs = []
        for i, job in enumerate(jobs):
            served[(f"a{i}", job.avatar.name)] = job.avatar.resolve()
            docs.append({"url": f"../a{i}/{job.avatar.name}", "camera": _camera_json(job.camera),
                         "window": [int(v) for v in job.window], "out_size": [int(v) for v in job.out_size],
                         "three_quarter_deg": 35, "other_id_blue": OTHER_ID_BLUE,
                         "id_textures": {"face": "../ids/face.png", "body": "../ids/body.png"}})
        (root / "jobs.json").write_text(json.dumps(docs))
        with serve(tools, served) as base:
            proc = subprocess.run(["node", str(tools / "likeness.mjs"), base, str(root / "jobs.json"), str(out)],
                                  cwd=tools, capture_output=True, text=True, timeout=timeout_s)
    if proc.returncode != 0:
        raise RuntimeError(f"the likeness renders failed (exit {proc.returncode}): {proc.stderr.strip()[-1500:]}")
    report = json.loads(proc.stdout)
    results = []
    for r in report["results"]:
        if "error" in r:
            results.append({"error": r["error"]})
            continue
        results.append({"front": cv2.imread(r["front"]), "three_quarter": cv2.imread(r["threeQuarter"]),
                        "id": cv2.imread(r["id"]), "files": {k: r[k] for k in ("front", "threeQuarter", "id")},
                        "renderer": r.get("renderer")})
    return results
