"""Body shape fitting from the depth map (paper §5.3.1) and the `body_fitter` node.

The stage reads top-down like the paper:

1. :func:`segment_subject` — background subtraction of D against the plate D_bg with the 5 cm
   tolerance, pixels without a reading handled, morphological clean-up, the largest connected
   body, and the average subject depth d_sub (§5.3.1, first paragraph).
2. :func:`height_from_silhouette` — h_sub from the silhouette's top and bottom by Eq. 3
   (x_m = d_sub · x_pix / f_d), as the paper does it.
3. :func:`height_from_depth_camera` — h_sub as the top of the head over the floor plane y = 0
   of the station frame, from the calibrated depth camera, with the geometry of a level sensor
   at ≈1 m looking *up* at a head whose top lies behind the face plane corrected (see there).
4. :func:`torso_widths` — the torso regions in proportion to the silhouette (below the T-pose
   arm line), scanned row by row, the largest segment of each row taken as torso (flying pixels
   rejected by depth), one width per region as a percentile (50th, 90th, 50th) of the row
   widths, metres by Eq. 3.
5. :func:`body_weights` — Eq. 4, v_m = clamp((x_m / h − a_0) / (a_m − a_0)), where a_0 and
   a_m are measured by the *same code* on depth maps of the rig's own B0 and B0 + B_m rendered
   into the same depth camera (:func:`rig_body_ratios`, cached per camera), and h is the body
   below the arm line (:func:`body_scale_m`; ``ratio_scale="height"`` for the paper's h_sub).
   With a female weight v_4 the base becomes B0 + v_4 B_4 (``compensate_female``).
6. :func:`body_qa` — advice for the operator: fully in view, on the mark, T-pose, one person,
   depth coverage.

Gender stylization (§5.3.2), which the node joins to the body fit, is :mod:`.gender` (the
classifiers), :mod:`.fisher` (training, evaluation) and :mod:`.gender_commands`.

Modules, one concept each: ``limits``, ``segmentation`` (1.), ``height`` (2./3.), ``torso`` (4./5.,
Eq. 4), ``render`` (the rig in the depth camera), ``ratios`` (a_0 / a_m), ``qa`` (6.), ``stage``
(:func:`~.stage.fit_body_shape`), ``presets`` (overrides), ``body_shape`` (the whole §5.3 stage),
``node``, ``commands``.
"""
