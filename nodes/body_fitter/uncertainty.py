"""How well the depth geometry determines the height (paper §5.3.1): one standard deviation.

The height from the depth camera (:func:`.height.height_from_depth_camera`) is
top = y_ray(z_vertex) − ρ (sec φ − 1), with y_ray = C_y + L · tan φ the grazing ray's height at the
vertex' horizontal distance L from the camera and z_vertex = z_front − Δ. Three sources:

- the silhouette's top row: the grazing ray's rise angle φ is known to σ_row / f rad (σ_row ≈
  0.5 px: the edge pixel is a mix of head and wall, flying pixels included), so
  σ_top = L / cos² φ · σ_row / f;
- the forehead's depth z_front: the median of n readings, each with the sensor's axial noise
  σ_z(Z), ≈ 1.25 σ_z / √n, enters through ∂top/∂z_front = tan φ;
- the head model (the vertex Δ behind the forehead): its height residual over the captures
  of the rig's head shapes it was fitted on (``avatarbooth stage fit-head-model``), σ ≈ 0.33 cm
  with Δ from the head's flanks (head_flanks.py), 0.48 cm with the fixed Δ where they were not
  measured.

They are independent; the variance is their sum.
"""
from __future__ import annotations

import math

#: the head-model residual of the Δ tan φ correction, metres (one standard deviation): Δ from
#: the head's flanks, and the fixed Δ
HEAD_MODEL_SIGMA_M = 0.0033
FIXED_HEAD_MODEL_SIGMA_M = 0.0048
#: uncertainty of the silhouette's top edge, depth pixels
TOP_ROW_SIGMA_PX = 0.5


def depth_sigma_m(z_m: float, sigma_at_2m: float = 0.0015) -> float:
    """Axial depth noise σ_z(Z), metres: ``sigma_at_2m`` at 2 m, growing with the square of the
    distance (Khoshelham & Elberink 2012 for the Kinect's triangulation; the Kinect v2's
    time-of-flight noise grows more slowly, so this is pessimistic beyond 2 m)."""
    return float(sigma_at_2m) * (float(z_m) / 2.0) ** 2


def height_uncertainty_m(head_top: dict, camera, n_front: int | None = None, sigma_at_2m: float = 0.0015) -> float:
    """One standard deviation of the depth-camera height, metres (see the module docstring).

    Args:
        head_top: :class:`.height.HeadTop` as a dict (ray_elevation_deg, front_z, vertex_z,
            n_front); camera: the depth :class:`~avatarbooth.cameras.Camera`; n_front: forehead
            readings (default head_top's).
    """
    phi = math.radians(float(head_top["ray_elevation_deg"]))
    C = camera.center
    L = abs(float(head_top["vertex_z"]) - float(C[2]))
    f = float(camera.K[1, 1])
    s_top = L / math.cos(phi) ** 2 * TOP_ROW_SIGMA_PX / f
    n = max(1, int(n_front if n_front is not None else head_top.get("n_front", 1) or 1))
    z = abs(float(head_top["front_z"]) - float(C[2]))
    s_front = abs(math.tan(phi)) * 1.25 * depth_sigma_m(z, sigma_at_2m) / math.sqrt(n)
    flanks = head_top.get("flank_recession_m")
    s_model = HEAD_MODEL_SIGMA_M if flanks is not None and math.isfinite(float(flanks)) else FIXED_HEAD_MODEL_SIGMA_M
    return math.sqrt(s_top ** 2 + s_front ** 2 + s_model ** 2)


def silhouette_height_uncertainty_m(d_sub: float, camera, sigma_at_2m: float = 0.0015) -> float:
    """One standard deviation of Eq. 3's height (silhouette extent at the body's depth d_sub):
    both edges' quantisation (σ_row each) and d_sub's noise scaled by the height; the method's
    own bias (the head's occluding contour, docs) is not included."""
    f = float(camera.K[1, 1])
    s_px = math.sqrt(2.0) * TOP_ROW_SIGMA_PX * d_sub / f
    return math.sqrt(s_px ** 2 + (1.8 * depth_sigma_m(d_sub, sigma_at_2m) / d_sub) ** 2)
