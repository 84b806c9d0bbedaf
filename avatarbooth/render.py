"""A small software renderer for synthetic captures: z-buffered triangle rasterization.

Used by the synthesizer (``avatarbooth.synth``) to image a mesh through a calibrated pinhole
``avatarbooth.cameras.Camera`` (paper §3: the stereo DSLRs and the depth sensor). The
rasterization itself is OpenCV 5's ``cv2.triangleRasterize`` (C++, z-buffered, perspective-
correct interpolation of three float attributes per vertex); this module maps our camera model
onto it and does texturing and shading in numpy:

- :func:`rasterize_attributes` renders up to three per-vertex float attributes plus the z-buffer
  for any region of interest (ROI) of a camera's image, exactly in our pixel convention
  ((0, 0) = centre of the top-left pixel, ``x_cam = R @ X + t``, ``K`` with ``fx == fy``);
- :func:`render_depth` renders camera-frame depth z (metres) — what a Kinect reports;
- :func:`render_textured` renders a textured, Lambert-shaded colour image: texture coordinates
  are interpolated as attributes and the texture is then sampled with ``cv2.remap``.

Lens distortion is not modelled (the synthetic stations have ``dist = 0``; paper §3.2 found the
55 mm lens distortion negligible).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from avatarbooth.cameras import Camera

#: depth-buffer value of pixels that no triangle covers (metres)
Z_FAR = 100.0
Z_NEAR = 0.05


@dataclass(frozen=True)
class Roi:
    """A pixel rectangle of a camera image: columns ``x0 .. x0+w-1``, rows ``y0 .. y0+h-1``."""

    x0: int
    y0: int
    w: int
    h: int

    @classmethod
    def full(cls, camera: Camera) -> "Roi":
        return cls(0, 0, int(camera.image_size[0]), int(camera.image_size[1]))

    def clip(self, camera: Camera) -> "Roi":
        W, H = camera.image_size
        x0, y0 = max(0, self.x0), max(0, self.y0)
        x1, y1 = min(W, self.x0 + self.w), min(H, self.y0 + self.h)
        return Roi(x0, y0, max(0, x1 - x0), max(0, y1 - y0))

    @property
    def slices(self) -> tuple[slice, slice]:
        return slice(self.y0, self.y0 + self.h), slice(self.x0, self.x0 + self.w)


def projected_roi(camera: Camera, points: np.ndarray, margin: float = 0.1) -> Roi:
    """The ROI bounding the projection of ``points`` (N, 3) station metres, grown by ``margin``
    (a fraction of its size on every side) and clipped to the image."""
    p = camera.project(points)
    lo, hi = p.min(axis=0), p.max(axis=0)
    pad = (hi - lo) * margin + 2
    lo, hi = np.floor(lo - pad).astype(int), np.ceil(hi + pad).astype(int)
    return Roi(int(lo[0]), int(lo[1]), int(hi[0] - lo[0] + 1), int(hi[1] - lo[1] + 1)).clip(camera)


def camera_to_raster_frame(camera: Camera, verts: np.ndarray, roi: Roi) -> tuple[np.ndarray, float]:
    """Station points -> the frame ``cv2.triangleRasterize`` images with a centred pinhole.

    OpenCV's rasterizer uses OpenGL's camera frame (x right, y up, looking down −z) with the
    principal point at the buffer centre, (w − 1)/2, (h − 1)/2 in our pixel convention, and a
    vertical field of view. A ROI whose principal point is elsewhere is a shear of the camera
    frame (x' = x + a z), which keeps z and so the depth buffer exact.

    Args:
        verts: (V, 3) station points, metres.
    Returns:
        (V, 3) float32 raster-frame points and the vertical field of view (radians).
    """
    K = camera.K
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    Xc = camera.to_camera(verts)
    x, y, z = Xc[:, 0], Xc[:, 1], Xc[:, 2]
    a = (cx - roi.x0 - (roi.w - 1) / 2.0) / fy
    b = (cy - roi.y0 - (roi.h - 1) / 2.0) / fy
    xs = (fx * x + K[0, 1] * y) / fy + a * z
    ys = y + b * z
    out = np.stack([xs, -ys, -z], axis=1).astype(np.float32)
    fov = 2.0 * np.arctan((roi.h / 2.0) / fy)
    return out, float(fov)


def rasterize_attributes(
    camera: Camera,
    verts: np.ndarray,
    triangles: np.ndarray,
    attributes: np.ndarray | None,
    roi: Roi | None = None,
    depth_buffer: np.ndarray | None = None,
    attribute_buffer: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Z-buffered rasterization of a triangle mesh with up to 3 interpolated vertex attributes.

    Args:
        camera: the pinhole camera (``dist`` ignored).
        verts: (V, 3) station points, metres.
        triangles: (T, 3) int vertex indices.
        attributes: (V, C) float, C <= 3, interpolated perspective-correctly; values should lie in
            [0, 1] (OpenCV's contract). None renders depth only.
        roi: the part of the image to render (default: the whole image).
        depth_buffer, attribute_buffer: buffers to draw over (a pre-rendered scene); created
            when None (depth filled with ``Z_FAR``, attributes with 0).
    Returns:
        attributes (h, w, 3) float32 and depth (h, w) float32: camera-frame z in metres,
        ``Z_FAR`` where nothing was drawn.
    """
    import cv2

    roi = roi or Roi.full(camera)
    rv, fov = camera_to_raster_frame(camera, verts, roi)
    tris = np.ascontiguousarray(triangles, dtype=np.int32)
    depth = depth_buffer if depth_buffer is not None else np.full((roi.h, roi.w), Z_FAR, np.float32)
    settings = cv2.TriangleRasterizeSettings()
    settings.setCullingMode(cv2.RASTERIZE_CULLING_NONE)
    if attributes is None:
        depth = cv2.triangleRasterizeDepth(rv, tris, depth, np.eye(4), fov, Z_NEAR, Z_FAR, settings)
        return np.zeros((roi.h, roi.w, 3), np.float32), depth
    attrs = np.zeros((len(rv), 3), np.float32)
    a = np.asarray(attributes, np.float32).reshape(len(rv), -1)
    attrs[:, : a.shape[1]] = a
    colour = attribute_buffer if attribute_buffer is not None else np.zeros((roi.h, roi.w, 3), np.float32)
    settings.setShadingType(cv2.RASTERIZE_SHADING_SHADED)
    colour, depth = cv2.triangleRasterize(rv, tris, attrs, colour, depth, np.eye(4), fov, Z_NEAR, Z_FAR, settings)
    return colour, depth


def render_depth(camera: Camera, verts: np.ndarray, triangles: np.ndarray, roi: Roi | None = None) -> np.ndarray:
    """(h, w) float32 camera-frame depth z of the mesh, metres; ``np.inf`` where it is absent."""
    _, depth = rasterize_attributes(camera, verts, triangles, None, roi)
    depth = depth.copy()
    depth[depth >= Z_FAR * 0.999] = np.inf
    return depth


def vertex_normals(verts: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(V, 3) unit area-weighted vertex normals of a mesh (zero for unused vertices).

    The face normals are the unnormalised cross products (their length is twice the area), so
    trimesh's mean of the adjacent faces' normals is the area-weighted normal.
    """
    import trimesh

    v = np.asarray(verts, np.float64)
    t = np.asarray(triangles)
    fn = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    return trimesh.geometry.mean_vertex_normals(len(v), t, fn)


def lambert_shading(normals: np.ndarray, light_dirs: np.ndarray, intensities: np.ndarray, ambient: float) -> np.ndarray:
    """(V,) Lambert shading ``ambient + Σ_l I_l max(0, n · l)`` of unit normals (V, 3).

    Args:
        light_dirs: (L, 3) unit vectors from the surface toward each light (station frame).
        intensities: (L,) light intensities.
    """
    d = np.asarray(light_dirs, float)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    return ambient + np.clip(normals @ d.T, 0.0, None) @ np.asarray(intensities, float)


def render_textured(
    camera: Camera,
    verts: np.ndarray,
    triangles: np.ndarray,
    uv_px: np.ndarray,
    texture: np.ndarray,
    shade: np.ndarray,
    roi: Roi | None = None,
    background: tuple[float, float, float] | np.ndarray = (128, 128, 128),
    shade_scale: float = 2.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Render a textured, shaded mesh into a ROI of a camera image.

    Args:
        verts: (V, 3) station metres; triangles: (T, 3).
        uv_px: (V, 2) texture coordinates in pixels of ``texture`` (x right, y down; pixel
            centres at integers).
        texture: (Ht, Wt, 3) uint8 BGR (an atlas when several materials share one pass).
        shade: (V,) shading factor per vertex, in [0, shade_scale].
        background: BGR of pixels that no triangle covers, or an (h, w, 3) image.
    Returns:
        image (h, w, 3) float32 BGR in 0..255 and coverage mask (h, w) bool.
    """
    import cv2

    th, tw = texture.shape[:2]
    attrs = np.stack(
        [(np.asarray(uv_px[:, 0]) + 0.5) / tw, (np.asarray(uv_px[:, 1]) + 0.5) / th, np.asarray(shade) / shade_scale],
        axis=1,
    )
    attr_img, depth = rasterize_attributes(camera, verts, triangles, np.clip(attrs, 0.0, 1.0), roi)
    mask = depth < Z_FAR * 0.999
    map_x = cv2.multiply(attr_img[..., 0], float(tw))
    map_y = cv2.multiply(attr_img[..., 1], float(th))
    map_x -= 0.5
    map_y -= 0.5
    colour = cv2.remap(texture, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    shade_img = cv2.multiply(attr_img[..., 2], float(shade_scale))
    colour = cv2.multiply(colour.astype(np.float32), cv2.merge([shade_img, shade_img, shade_img]))
    bg = np.asarray(background, np.float32)
    if bg.ndim == 1:
        out = np.empty_like(colour)
        out[:] = bg
    else:
        out = bg.astype(np.float32).copy()
    cv2.copyTo(colour, mask.astype(np.uint8), out)
    return out, mask
