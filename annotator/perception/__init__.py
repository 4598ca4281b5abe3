"""Perception for the Pose-Object Graph: detectors, image decoding, depth back-projection, calibration.

- ``detectors``: one ``Detector`` interface (image in, labelled boxes with scores and optional masks
  out) with the ``sim``, ``precomputed`` and ``yolo-world`` back-ends.
- ``images``: decoding of the ingest stage's encoded images (depth to float32 metres).
- ``backprojection``: ``P_cam = D · K⁻¹ (u, v, 1)ᵀ`` and the three depth modes.
- ``calibration``: the end-effector reprojection self-check (``annotate calibrate``).
"""
