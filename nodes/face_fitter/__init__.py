"""Face fitter node: the 15 face identity weights from the 3-D landmarks (paper §5.2, Eq. 2).

    E(w, R, t) = Σ_i ‖ S_i · (q_i − (R · M_i(w) + t)) ‖²,   0 ≤ w_k ≤ 1          (Eq. 2)

q_i are the triangulated landmarks (station frame, metres), M_i(w) = F0_i + Σ_k w_k (F_k − F0)_i
the rig's landmark vertices (§4.2), S_i = diag(1, 1, 1) for the inner landmarks and
diag(0.5, 0.5, 0) for the outer contour 0–16, whose triangulated depth drifts because the
detected contour slides along the chin with the viewpoint. The paper applies S_i in "the camera
coordinate system established during the setup calibration"; we apply it in the station frame,
whose z axis (toward the cameras) is the stereo pair's common viewing axis to within the toe-in
of the cameras (≈ 4°), so "x-y" there is the paper's image-plane distance.

Minimised by Levenberg–Marquardt with the exact Jacobian: ∂M_i/∂w_k is the rig's constant
``landmark_basis``, the rotation is an axis-angle vector whose exact derivative comes from
``cv2.Rodrigues``; bounds by an active set (a weight on a bound whose gradient points outward is
held) and projection of the step; stop at a relative cost decrease or step below 1e-10, or 50
iterations (the paper's Ceres settings). The rigid transform compensates head pose and the
rig/station offset; it is not an output (§5.2).

Modules: :mod:`.eq2` (Eq. 2 and its minimiser), :mod:`.fit` (:func:`~.fit.fit_face_shape`, the
calibrated MAP fit), :mod:`.ipd`, :mod:`.node`, :mod:`.commands` (``fit-face``, ``fit-face-model``).
Design notes and measurements: docs/FACE_FIT.md.
"""
