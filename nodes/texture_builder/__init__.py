"""Face texture generation: the subject's face warped into the rig's texture layout (paper §5.1).

The best camera's face crop is warped onto the rig's 1024² reference face texture ``I_ref``
(§4.1, Fig. 4) by moving-least-squares image deformation (Schaefer et al. 2006, the paper's
[44]) driven by 178 control points: the 68 landmarks plus two points inserted between
consecutive landmarks along each facial contour (§5.1, Fig. 9). The warped face is composited
into ``I_ref`` through the artist mask ``I_mask`` (Eq. 1), and the specular highlights of the
lighting rig are inpainted out of the eyes (Fig. 10). Beyond the paper (its Fig. 16): outside
the mask, ``I_ref``'s skin is recoloured toward the subject's own skin tone sampled from the
cheeks and forehead, so a head without a helmet shows no seam of a foreign skin. Two more
deviations, both in :func:`build_texture_plan`: the eye openings of p_ref are added to I_mask
(the eyes must come from the photo even where the head mesh has holes for them), and I_mask is
limited to the face region bounded by the jaw contour (:func:`face_region_mask`), because beyond
it the photo shows hair, ears or background.

Direction of the warp: for every texture pixel we need the position in the crop it samples, so
MLS is solved with control points ``p = p_ref`` (texture pixels) and ``q`` = the crop's
points, evaluated at texture positions ``v``; the result is a backward map for ``cv2.remap``.
With ``p`` fixed by the rig, every MLS variant used here is linear in ``q`` (affine,
similarity) or a normalisation of a linear function of ``q`` (rigid), so the weights, moment
matrices and their inverses at the grid points are folded once per rig into one matrix
(:class:`MLSOperator`); per capture the warp is a matrix product with ``q``.

Modules, one concept each: ``control_points`` (Fig. 9), ``mls`` (Schaefer et al.), ``grid`` and
``warp`` (the fast grid warp), ``plan`` (per-rig precomputation), ``checks`` (input checks), ``skin``
(Fig. 16 tone), ``composite`` (Eq. 1), ``highlights`` (Fig. 10), ``stage``
(:func:`~.stage.build_face_texture`), ``png``, ``layout``, ``debug``, ``evaluation``, ``node``,
``commands`` (``texture``, ``bench-texture``, ``eval-texture``).
"""
