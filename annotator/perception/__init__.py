"""Perception for the Pose-Object Graph: its inputs, the graph itself, detectors, depth, calibration.

- ``inputs``: the graph's inputs of one episode (frame table, batched FK, camera poses, images decoded
  when read): ``load_graph_inputs``, ``frame_images``.
- ``posegraph``: the per-frame Pose-Object Graph (Algorithm 1): ``build_graphs``.
- ``tracking``: causal temporal fusion of object estimates, one track per object (``[graph] temporal``).
- ``boxes``: which boxes the graph keeps (classes, clipped, per-class scores, NMS): ``filter_detections``.
- ``grasp``: the episode-level rules of the ``centroid`` mode: ``held_by``, ``keep_through_occlusion``.
- ``detectors``: one ``Detector`` interface (image in, labelled boxes with scores and optional masks
  out) with the ``sim``, ``precomputed`` and ``yolo-world`` back-ends.
- ``images``: the one decoder of the ingest stage's encoded images (depth to float32 metres).
- ``backprojection``: ``P_cam = D · K⁻¹ (u, v, 1)ᵀ`` and the three depth modes.
- ``kernels``: the compiled (Numba) ``centroid`` kernels the graph uses, equal to ``backprojection``'s.
- ``calibration``: the end-effector reprojection self-check (``annotate calibrate``).
- ``evaluation``: object-position accuracy against the simulator's truth.

Nothing here imports ``annotator.stages``: the graph stage (``stages/graph.py``) adapts these to the
work folder.
"""
