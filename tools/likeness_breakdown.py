"""Where an `avatarbooth eval likeness` run's shape error and colour seam come from.

    python tools/likeness_breakdown.py CAPTURES OUT --faces ../shared/data/faces_london

CAPTURES and --faces as given to `eval likeness`, OUT its --out folder (renders/, avatars/).
Prints, over the subjects rendered:
- the 68-landmark NME per landmark group (jaw 0-16, brows 17-26, nose 27-35, eyes 36-47, mouth
  48-67) after the similarity alignment over all 68 (avatarbooth.likeness.metrics), for the
  render against the source photo, the c1 photo against it and the render against the c1 photo;
  the NME without the mouth (aligned on 0-47); the render's jaw width, mouth width and
  nose-to-chin height over the c1 photo's; how many source photos smile or open the mouth;
- the seam per direction: the CIEDE2000 of `metrics.colour_seam` in each of its 24 sectors
  (0° = image right, 90° = down), with the outside-minus-face L*, a*, b*;
- the teeth seen in the closed mouth: id-pass pixels of face material that is neither the
  photo's face nor skin (the teeth and the tongue) in the mouth's box of each front render.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

GROUPS = {"jaw": range(0, 17), "brows": range(17, 27), "nose": range(27, 36), "eyes": range(36, 48),
          "mouth": range(48, 68)}


def group_errors(points: np.ndarray, ref: np.ndarray) -> tuple[list, float]:
    """([error per group..., all] over the ref's outer-eye-corner distance, the error without
    the mouth aligned on 0-47) of ``points`` (68, 2) against ``ref`` (68, 2)."""
    from avatarbooth.likeness import metrics

    d = float(np.linalg.norm(ref[36] - ref[45]))
    e = np.linalg.norm(metrics.similarity_align(points, ref) - ref, axis=1) / d
    k = list(range(48))
    no_mouth = float(np.linalg.norm(metrics.similarity_align(points[k], ref[k]) - ref[k], axis=1).mean() / d)
    return [float(e[list(g)].mean()) for g in GROUPS.values()] + [float(e.mean())], no_mouth


def seam_sectors(render, id_img, sectors: int = 24):
    """{sector: (CIEDE2000, outside − face Lab (3,))} as `metrics.colour_seam` measures them."""
    import cv2
    from skimage.color import deltaE_ciede2000

    from avatarbooth.likeness import metrics

    mask, outside = metrics.id_masks(id_img, outside_below=0.5)
    inner = mask > 0.95
    if not inner.any() or not outside.any():
        return {}
    d_out = cv2.distanceTransform((~outside).astype(np.uint8), cv2.DIST_L2, 3)
    d_in = cv2.distanceTransform((~inner).astype(np.uint8), cv2.DIST_L2, 3)
    band_in = inner & (d_out <= d_out[inner].min() + metrics.BAND_PX)
    band_out = outside & (d_in <= d_in[outside].min() + metrics.BAND_PX)
    ys, xs = np.nonzero(inner)
    yy, xx = np.mgrid[0:mask.shape[0], 0:mask.shape[1]]
    sector = ((np.arctan2(yy - ys.mean(), xx - xs.mean()) + np.pi) / (2 * np.pi) * sectors).astype(int) % sectors
    lab = metrics._lab(render)     # the CIELAB colour_seam itself uses
    out = {}
    for k in range(sectors):
        a, b = band_in & (sector == k), band_out & (sector == k)
        if a.sum() >= 10 and b.sum() >= 10:
            la, lb = lab[a].mean(0), lab[b].mean(0)
            out[k] = (float(deltaE_ciede2000(la, lb)), lb - la)
    return out


def teeth_pixels(id_img) -> int:
    """Id-pass pixels in the mouth's box (rows 50-85 %, columns 25-75 % of the render) of face
    material (B = 128) outside the photo's face (R = 0) and not skin (G = 0)."""
    h, w = id_img.shape[:2]
    box = id_img[int(h * 0.5):int(h * 0.85), int(w * 0.25):int(w * 0.75)].astype(int)
    return int(((np.abs(box[..., 0] - 128) < 24) & (box[..., 1] < 24) & (box[..., 2] < 24)).sum())


def main(argv=None) -> int:
    import cv2

    from avatarbooth.likeness import metrics
    from avatarbooth.likeness.evaluate import load_subject
    from avatarbooth.nodes.texture_builder.tone import mouth_needs_fill
    from avatarbooth.recording import list_captures

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("captures")
    p.add_argument("out")
    p.add_argument("--faces", required=True)
    args = p.parse_args(argv)
    out = Path(args.out)
    folders = [f for f in list_captures(args.captures) if (f / "truth.json").is_file()]
    subjects = [load_subject(f, out / "avatars", Path(args.faces)) for f in folders]
    have = [s for s in subjects if s.avatar is not None]     # the renders are numbered over these
    rows = {"avatar vs photo": [], "c1 vs photo": [], "avatar vs c1": []}
    no_mouth = {k: [] for k in rows}
    ratios, smiling, seams, teeth = [], 0, {}, []
    for i, s in enumerate(have):
        render = cv2.imread(str(out / "renders" / f"{i}_front.png"))
        id_img = cv2.imread(str(out / "renders" / f"{i}_id.png"))
        src, c1 = metrics.read_face(s.photo), metrics.read_face(s.c1_crop)
        if render is None or id_img is None or src is None or c1 is None:
            print(f"{s.capture_id}: no render or no face found; left out", file=sys.stderr)
            continue
        av = metrics.read_face(render, metrics.rect_of_points(c1.landmarks))
        smiling += bool(mouth_needs_fill(src.landmarks))
        teeth.append(teeth_pixels(id_img))
        for k, (dk, e) in seam_sectors(render, id_img).items():
            seams.setdefault(k, []).append((dk, e))
        if av is None:
            continue
        for key, a, b in (("avatar vs photo", av.landmarks, src.landmarks), ("c1 vs photo", c1.landmarks, src.landmarks),
                          ("avatar vs c1", av.landmarks, c1.landmarks)):
            g, nm = group_errors(np.asarray(a, float), np.asarray(b, float))
            rows[key].append(g)
            no_mouth[key].append(nm)
        a = metrics.similarity_align(np.asarray(av.landmarks, float), np.asarray(c1.landmarks, float))
        b = np.asarray(c1.landmarks, float)
        ratios.append([np.linalg.norm(a[16] - a[0]) / np.linalg.norm(b[16] - b[0]),
                       np.linalg.norm(a[54] - a[48]) / np.linalg.norm(b[54] - b[48]),
                       (a[8, 1] - a[27, 1]) / (b[8, 1] - b[27, 1])])
    print("shape NME per group:", " ".join(GROUPS), "all | without the mouth")
    for key, v in rows.items():
        if v:
            print(f"  {key:16s} n={len(v):2d}", " ".join(f"{x:.4f}" for x in np.mean(v, 0)), f"| {np.mean(no_mouth[key]):.4f}")
    if ratios:
        r = np.mean(ratios, 0)
        print(f"render / c1 photo: jaw width {r[0]:.3f}, mouth width {r[1]:.3f}, nose-to-chin height {r[2]:.3f}")
    print(f"source photos smiling or with the mouth open: {smiling} of {len(teeth)}")
    print("seam per sector (angle, n, CIEDE2000, outside - face L* a* b*):")
    for k in sorted(seams):
        de = np.mean([x[0] for x in seams[k]])
        dl = np.mean([x[1] for x in seams[k]], 0)
        print(f"  {((k + 0.5) * 15 - 180) % 360:6.1f}° n={len(seams[k]):2d} {de:5.2f}  {dl[0]:+5.1f} {dl[1]:+5.1f} {dl[2]:+5.1f}")
    print(f"teeth px in the closed mouth: total {sum(teeth)}, renders with any {sum(t > 0 for t in teeth)} of {len(teeth)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
