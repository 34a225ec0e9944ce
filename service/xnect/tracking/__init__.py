"""Stage III (paper section 5): temporally coherent multi-person motion capture.

Public API:
- ``tracker.Tracker(camera, options=TrackerOptions())``: ``update(frame_bgr, poses,
  timestamp_us) -> list[TrackedPerson]``, ``reset()``; one instance per stream.
- ``camera.Camera`` (``from_fov``, ``from_intrinsics``), ``camera.GroundPlane``.
- ``kinematics``: ``DOF_LAYOUT``, ``forward_kinematics``,
  ``skeleton_json()`` (served by ``xnect skeleton``).
- ``fitting``: ``FitProblem``, ``FitWeights``, ``fit``, ``initialise``.
- ``one_euro.OneEuroFilter``; ``identity`` (histograms, distances, Hungarian ``assign``).
- ``bvh.write_bvh(frames, fps, out_dir)``, ``bvh.read_bvh``; ``wire.people_to_wire``.
- ``xnect bench stage3`` lives in ``bench/xnect_bench/stage3.py`` (beside the library).
"""
