"""The synthetic subject's upper eyelids, opened so the pupil shows as it does in a real eye.

The synthesizer paints the photo's iris on the rig's eyeball and turns the eyeball toward the
cameras (:mod:`avatarbooth.synth.gaze`), but the lids are the rig's, of the subject's face
identity, and stay where they are. Measured on 20 captures (``synth --faces faces_london``, seed
11), the rig's upper lid then hides the photo's pupil in most of them: a red dot painted at the
photo's pupil is at the truth's pupil when the head is not rendered and invisible when it is, and
the iris model, seeing only the iris below the lid, puts the pupil 0.5–6.7 mm low and 0.2 mm
outward on average (the visible part of an iris cut by a lid that is not level across the eye),
which the triangulation turns into an IPD 0.38 mm too wide. A real eye looking at the camera
shows its pupil: the upper lid margin sits 4–5 mm above the corneal light reflex (the margin
reflex distance MRD1; below 2 mm is ptosis, Putterman 1981, *Margin reflex distance*), and the
lid follows the eye in vertical gaze (Becker & Fuchs 1988, *Lid–eye coordination during
vertical gaze changes*), so turning an eye up does not tuck its pupil under the lid.

:func:`open_upper_lids` therefore raises each upper lid with the rig's own ``eyeWide`` shape
(ARKit's: the upper lid up, the eyeball untouched) until the lid margin, seen from both DSLRs,
is at least an MRD1 drawn for the subject above the pupil, and never lowers it.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: MRD1 drawn for a subject, mm: the low half of the normal adult range (4–5 mm), as the rig's
#: lids allow (``eyeWide`` at most raises them ≈ 3.6 mm)
MRD1_RANGE_MM = (3.0, 4.5)
#: largest ``eyeWide`` weight used (1 = the shape as authored)
MAX_WIDE = 1.5
WIDE_SHAPES = ("eyeWideRight", "eyeWideLeft")


@dataclass(frozen=True)
class LidOpening:
    """What :func:`open_upper_lids` did, per eye [right, left]: the ``eyeWide`` weights and the
    MRD1 before and after, mm (the lid margin's distance above the pupil over the eyeball, seen
    from the worse of the two DSLRs; 8 = nothing hides it within 8 mm)."""

    wide: tuple[float, float]
    mrd1_before_mm: tuple[float, float]
    mrd1_mm: tuple[float, float]
    target_mm: float
    #: the right eye's ``eyeBlink`` weight when it was then partly closed (:func:`lower_upper_lid`)
    droop_blink: float | None = None

    def to_json(self) -> dict:
        out = {"eye_wide": [round(w, 4) for w in self.wide],
               "mrd1_before_mm": [round(m, 2) for m in self.mrd1_before_mm],
               "mrd1_mm": [round(m, 2) for m in self.mrd1_mm], "mrd1_target_mm": round(self.target_mm, 2)}
        if self.droop_blink is not None:
            out["droop_blink_right"] = round(self.droop_blink, 4)
        return out


def ray_hits(origins: np.ndarray, targets: np.ndarray, tris: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """(N,) bool: does the segment origin→target cross any triangle (Möller–Trumbore)?

    Args:
        origins, targets: (N, 3) metres; tris: (T, 3, 3) triangle corners, metres.
    """
    a, b, c = tris[:, 0], tris[:, 1], tris[:, 2]
    e1, e2 = b - a, c - a
    out = np.zeros(len(origins), bool)
    for i, (o, t) in enumerate(zip(np.asarray(origins, np.float64), np.asarray(targets, np.float64))):
        d = t - o
        p = np.cross(d, e2)
        det = np.einsum("ij,ij->i", e1, p)
        ok = np.abs(det) > 1e-18
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        s = o - a
        u = np.einsum("ij,ij->i", s, p) * inv
        q = np.cross(s, e1)
        v = (q @ d) * inv
        tt = np.einsum("ij,ij->i", e2, q) * inv
        out[i] = bool(np.any(ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (tt > eps) & (tt < 1.0)))
    return out


def mrd1_mm(centre: np.ndarray, pupil: np.ndarray, up: np.ndarray, cameras, tris: np.ndarray,
            step_mm: float = 0.25, reach_mm: float = 8.0) -> float:
    """The margin reflex distance of one eye, mm: how far above the pupil (along the head's
    ``up``, over the eyeball sphere through the pupil about ``centre``) the first point hidden
    from any of ``cameras`` lies; 0 when the pupil itself is hidden.

    Args:
        centre, pupil: (3,) metres; up: (3,) the head's up axis; cameras: objects with
            ``.center``; tris: (T, 3, 3) the lid and face triangles near the eye, metres.
    """
    c, p = np.asarray(centre, np.float64), np.asarray(pupil, np.float64)
    r = float(np.linalg.norm(p - c))
    d = (p - c) / r
    u = np.asarray(up, np.float64) - d * float(np.asarray(up, np.float64) @ d)
    u /= np.linalg.norm(u)
    s = np.arange(0.0, reach_mm + 1e-9, step_mm) * 1e-3
    q = c + r * (d[None] + (s / r)[:, None] * u[None])
    q = c + r * (q - c) / np.linalg.norm(q - c, axis=1, keepdims=True)
    hidden = np.zeros(len(s), bool)
    for cam in cameras:
        hidden |= ray_hits(q, np.repeat(np.asarray(cam.center, np.float64)[None], len(q), 0), tris)
    k = np.nonzero(hidden)[0]
    return float(s[k[0]] * 1e3) if len(k) else float(reach_mm)


def _near_eye_triangles(rig, verts: np.ndarray, centre: np.ndarray, radius_m: float = 0.025) -> np.ndarray:
    """(T, 3) the head and body triangles with a corner within ``radius_m`` of an eye centre."""
    tris = np.concatenate([np.asarray(rig.parts[n].triangles) for n in ("head", "body") if n in rig.parts])
    near = np.linalg.norm(verts - centre, axis=1) < radius_m
    return tris[near[tris].any(1)]


def open_upper_lids(rig, verts: np.ndarray, face_verts: np.ndarray, centres: np.ndarray, pupils: np.ndarray,
                    head_rotation: np.ndarray, cameras, rng: np.random.Generator
                    ) -> tuple[np.ndarray, np.ndarray, LidOpening]:
    """Raise each upper lid (the rig's ``eyeWide`` shape) until its MRD1 (:func:`mrd1_mm`) is at
    least a value drawn from :data:`MRD1_RANGE_MM` (bisection on the weight in [0,
    :data:`MAX_WIDE`]; a lid already that high is left alone).

    Args:
        verts: (V, 3) the subject as shown, station metres (eyes turned); face_verts: (V, 3) the
            unposed face mesh; centres, pupils: (2, 3) eyeball centres and turned pupils [right,
            left], station metres; head_rotation: (3, 3) the shown head's rotation from the rig
            frame (the eye region is rigid and metric in a synthetic subject); cameras: the DSLRs.
    Returns: (verts (V, 3), face_verts (V, 3) with the lids opened, :class:`LidOpening`).
    """
    names = list(rig.anim_names)
    if not all(n in names for n in WIDE_SHAPES):
        return verts, face_verts, LidOpening((0.0, 0.0), (np.nan, np.nan), (np.nan, np.nan), np.nan)
    R = np.asarray(head_rotation, np.float64)
    up = R @ np.array([0.0, 1.0, 0.0])
    target = float(rng.uniform(*MRD1_RANGE_MM))
    X = np.array(verts, np.float64, copy=True)
    F = np.array(face_verts, np.float64, copy=True)
    wide, before, after = [], [], []
    for k, shape in enumerate(WIDE_SHAPES):
        delta = np.asarray(rig.anim_deltas[names.index(shape)], np.float64)
        moved = np.linalg.norm(delta, axis=1) > 0
        tris = _near_eye_triangles(rig, X, centres[k])

        def mrd(w: float) -> float:
            Y = X.copy()
            Y[moved] += w * delta[moved] @ R.T
            return mrd1_mm(centres[k], pupils[k], up, cameras, Y[tris])

        m0 = mrd(0.0)
        lo, hi = 0.0, MAX_WIDE
        if m0 >= target:
            hi = 0.0
        elif mrd(MAX_WIDE) < target:
            lo = MAX_WIDE
        else:
            for _ in range(7):
                mid = 0.5 * (lo + hi)
                lo, hi = (lo, mid) if mrd(mid) >= target else (mid, hi)
        w = hi if hi > 0.0 and lo < MAX_WIDE else lo
        X[moved] += w * delta[moved] @ R.T
        F[moved] += w * delta[moved]
        wide.append(float(w))
        before.append(m0)
        after.append(mrd(0.0) if w == 0.0 else mrd1_mm(centres[k], pupils[k], up, cameras, X[tris]))
    return X, F, LidOpening(tuple(wide), tuple(before), tuple(after), target)


BLINK_SHAPES = ("eyeBlinkRight", "eyeBlinkLeft")


def lower_upper_lid(rig, verts: np.ndarray, face_verts: np.ndarray, centres: np.ndarray, pupils: np.ndarray,
                    head_rotation: np.ndarray, cameras, mrd1_target_mm: float, eye: int = 0
                    ) -> tuple[np.ndarray, np.ndarray, float, float]:
    """A partly closed eye: lower the upper lid of ``eye`` (0 the subject's right, 1 the left)
    with the rig's ``eyeBlink`` shape, the least weight that brings its MRD1 (:func:`mrd1_mm`)
    down to ``mrd1_target_mm`` (0: the lid margin on the pupil; a drooping lid, ptosis, or a
    squint against the light), by bisection on the weight in [0, 1].

    Args: as :func:`open_upper_lids`. Returns: (verts (V, 3), face_verts (V, 3), the blink
    weight, the MRD1 reached, mm).
    """
    names = list(rig.anim_names)
    shape = BLINK_SHAPES[eye]
    R = np.asarray(head_rotation, np.float64)
    up = R @ np.array([0.0, 1.0, 0.0])
    delta = np.asarray(rig.anim_deltas[names.index(shape)], np.float64)
    moved = np.linalg.norm(delta, axis=1) > 0
    X = np.array(verts, np.float64, copy=True)
    F = np.array(face_verts, np.float64, copy=True)
    tris = _near_eye_triangles(rig, X, centres[eye])

    def mrd(w: float) -> float:
        Y = X.copy()
        Y[moved] += w * delta[moved] @ R.T
        return mrd1_mm(centres[eye], pupils[eye], up, cameras, Y[tris])

    lo, hi = 0.0, 1.0
    if mrd(0.0) <= mrd1_target_mm:
        hi = 0.0
    else:
        for _ in range(8):
            mid = 0.5 * (lo + hi)
            lo, hi = (lo, mid) if mrd(mid) <= mrd1_target_mm else (mid, hi)
    X[moved] += hi * delta[moved] @ R.T
    F[moved] += hi * delta[moved]
    return X, F, float(hi), mrd(0.0) if hi == 0.0 else mrd1_mm(centres[eye], pupils[eye], up, cameras, X[tris])
