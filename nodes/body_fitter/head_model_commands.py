"""``avatarbooth stage fit-head-model``: the vertex-offset model of :mod:`.head_flanks`, fitted on
synthetic captures of the rig's own heads (truth.json's height), printed for
:data:`.head_flanks.VERTEX_MODEL`. Fit it on captures of their own seeds, never on the captures
the height is evaluated on."""
from __future__ import annotations

import dataclasses
import json

import numpy as np

from avatarbooth.cli import command_error

from .floor import head_top_point, height_over_floor, plate_floor
from .height import HeadTop, height_from_depth_camera
from .head_flanks import fit_vertex_model
from .limits import BodyFitError, BodyLimits
from .segmentation import segment_subject


def vertex_offset_for_height(head: HeadTop, camera, floor, height_m: float) -> float:
    """The Δ (metres behind the forehead) that puts ``head``'s top at ``height_m`` over ``floor``
    (the calibrated y = 0 when None): the top moves along the grazing ray, so its height is
    affine in Δ and two evaluations solve it."""
    def top(delta: float) -> float:
        h = dataclasses.replace(head, vertex_z=head.front_z - delta, ray_height_at_vertex=0.0, height_m=0.0)
        p = head_top_point(h, camera)
        return height_over_floor(p, floor) if floor is not None else float(p[1])

    h0, h1 = top(0.0), top(0.1)
    if abs(h1 - h0) < 1e-9:
        raise BodyFitError("the grazing ray is level: the vertex offset does not change the height")
    return 0.1 * (height_m - h0) / (h1 - h0)


def head_model_samples(folders, limits: BodyLimits | None = None) -> list[dict]:
    """Per capture with a truth height: the flanks (r, a) and the Δ its truth needs (metres)."""
    from avatarbooth.recording import read_capture

    limits = limits or BodyLimits()
    out = []
    for folder in folders:
        cap = read_capture(folder)
        if cap.truth is None or cap.truth.get("height_m") is None:
            continue
        camera = cap.calibration.depth
        seg = segment_subject(cap.depth, cap.background, camera, limits)
        head = height_from_depth_camera(seg, camera, limits, cap.depth, cap.background)
        floor = plate_floor(cap.background, camera) if limits.floor_from_plate else None
        out.append({"capture_id": cap.capture_id, "recession_m": head.flank_recession_m,
                    "half_breadth_m": head.head_half_breadth_m, "phi_deg": head.ray_elevation_deg,
                    "delta_true_m": vertex_offset_for_height(head, camera, floor, float(cap.truth["height_m"]))})
    return out


def fit_head_model(folders, limits: BodyLimits | None = None) -> dict:
    """The least-squares (α, β, γ, ρ) over the captures, the fixed Δ (their mean, ρ = 0) and the
    height residuals (metres) either way."""
    rows = head_model_samples(folders, limits)
    used = [r for r in rows if np.isfinite(r["recession_m"]) and np.isfinite(r["half_breadth_m"])]
    phi = np.radians([r["phi_deg"] for r in used])
    coef, sd = fit_vertex_model([(r["recession_m"], r["half_breadth_m"], p, r["delta_true_m"]) for r, p in zip(used, phi)])
    d = np.array([r["delta_true_m"] for r in used])
    a, b, g, rho = coef
    pred = (a + b * np.array([r["recession_m"] for r in used]) + g * np.array([r["half_breadth_m"] for r in used])
            - rho * np.tan(phi / 2.0))
    fixed = float(d.mean())
    h_model, h_fixed = (pred - d) * np.tan(phi), (fixed - d) * np.tan(phi)

    def stats(e):
        return {"mean_abs": float(np.abs(e).mean()), "max_abs": float(np.abs(e).max()), "sd": float(e.std())}

    return {"n": len(used), "n_captures": len(rows), "model": [round(c, 4) for c in coef], "delta_sd_m": sd,
            "fixed_delta_m": fixed, "fixed_delta_sd_m": float(d.std()),
            "height_residual_m": {"model": stats(h_model), "fixed": stats(h_fixed)}}


def _cmd_fit_head_model(args) -> int:
    from pathlib import Path

    folders = []
    for root in args.captures:
        p = Path(root)
        if not p.is_dir():
            return command_error(f"{root}: not a folder of captures (make some with `avatarbooth synth --out {root}`)")
        folders += [p] if (p / "depth.png").exists() else sorted(q for q in p.iterdir() if (q / "depth.png").exists())
    try:
        out = fit_head_model(folders)
    except (BodyFitError, ValueError) as exc:
        return command_error(f"fit-head-model: {exc}")
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    a, b, g, rho = out["model"]
    print(f"head model over {out['n']} of {out['n_captures']} captures: Δ = {a:.4f} + {b:.3f} r + {g:.3f} a, ρ = {rho:.4f}  "
          f"(Δ residual {100 * out['delta_sd_m']:.2f} cm; fixed Δ {100 * out['fixed_delta_m']:.2f} ± "
          f"{100 * out['fixed_delta_sd_m']:.2f} cm)")
    for k in ("model", "fixed"):
        r = out["height_residual_m"][k]
        print(f"  height residual, {k:5s}: mean {100 * r['mean_abs']:.2f} cm, max {100 * r['max_abs']:.2f} cm, sd {100 * r['sd']:.2f} cm")
    return 0


def register(subparsers) -> None:
    """``fit-head-model CAPTURES...`` (placed as ``avatarbooth stage fit-head-model``)."""
    p = subparsers.add_parser("fit-head-model", help="fit the body fitter's vertex-offset model (head_flanks.py) "
                                                     "on synthetic captures of the rig's heads")
    p.add_argument("captures", nargs="+", help="folders of synthetic captures (with truth.json)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_fit_head_model)
