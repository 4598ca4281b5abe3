"""The Pose-Object Graph built live, one control step at a time, with the graph stage's code.

Forward kinematics (``kinematics.RobotModel``), the camera mount (``kinematics.resolve_mount``), the
``sim`` detector with the pipeline's noise model (``perception.detectors.SimDetector``), the depth
decoder (``perception.images.decode_depth``) and the per-frame graph with its grasp rule
(``perception.frame_graph``) are the ones ``annotate graph`` runs; only the inputs differ: the live
joint state and the rendered depth and segmentation instead of the work folder's tables. The box filter
(``perception.boxes``) and, with ``[graph] temporal = "causal"``, the causal tracker
(``perception.tracking``, one per builder: one episode, steps in order) are the graph stage's too; the
episode-level rule that looks at later frames (``keep_through_occlusion``, ``temporal = "none"``) cannot
run live.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class LiveGraph:
    """One step's graph as the policy takes it (the shard's ``graph.*`` columns) plus who holds what."""

    node_pos: np.ndarray  # (N, 3) float32, NaN where invalid
    node_types: list[str]
    node_labels: list[str]
    node_valid: np.ndarray  # (N,) bool
    edges: np.ndarray  # (E, 2) int64
    # Per end effector (``[robot] end_effectors`` order): the label of the object it holds, or None.
    held: tuple[str | None, ...]


class OnlineGraphBuilder:
    """Builds the graph of the ``[graph] camera`` for a live scene (see the module docstring)."""

    def __init__(self, cfg: Any, scene: Any, width: int, height: int, episode: str) -> None:
        from annotator.kinematics import RobotModel, resolve_mount
        from annotator.perception.detectors import SimDetector
        from annotator.sim.generate import intrinsics

        self.cfg = cfg
        g = cfg.graph
        self.camera = g.camera
        if g.detector != "sim":
            from annotator.eval.env import EvalError

            raise EvalError(f"{cfg.source}: [graph] detector is '{g.detector}'; closed-loop evaluation in the "
                            f"simulator builds the graph with the 'sim' detector")
        self.model = RobotModel.from_config(cfg.robot)
        self.layout = self.model.graph_layout()
        cam = cfg.cameras[self.camera]
        # The simulated optical frames are URDF links, as the /tf_static the simulator writes says.
        self.mount = resolve_mount(self.model, [], cam.frame, "the simulated robot")
        self.depth_scale = float(cam.depth_scale)
        self.K = intrinsics(width, height, scene.fovy_deg[self.camera])
        self.width, self.height = width, height
        fingers = [link for ee in cfg.robot.end_effectors for link in self.model.gripper(ee).finger_links]
        self.links = list(dict.fromkeys([*self.layout.links, self.mount.link, *fingers]))
        labels = {int(v): str(k) for k, v in scene.seg_ids.items()}
        self.detector = SimDetector(labels, g.classes, g.noise, episode, "the simulated scene")
        self.episode = episode
        self.classes = set(g.classes)
        from annotator.perception.tracking import Tracker

        # One tracker per episode ([graph] temporal = "causal"): the online graph fuses objects over time
        # exactly as the graph stage does (causal: nothing of later steps is needed).
        self.tracker = Tracker(g.classes) if g.temporal == "causal" else None

    def build(self, q: np.ndarray, depth_mm: np.ndarray, segmentation: np.ndarray, frame_index: int) -> LiveGraph:
        """The graph at joint state ``q`` ([robot] joints order) from the camera's depth and ids."""
        from annotator.eval.env import CONTROL_FPS
        from annotator.perception.boxes import filter_detections
        from annotator.perception.detectors import DetectorInput
        from annotator.perception.grasp import gripper_states_from
        from annotator.perception.images import decode_depth
        from annotator.perception.posegraph import frame_graph

        g = self.cfg.graph
        T = self.model.link_poses(np.asarray(q, dtype=np.float64)[None], self.links)
        link_T = {link: T[:, i] for i, link in enumerate(self.links)}
        robot = np.stack([link_T[link][:, :3, 3] for link in self.layout.links], axis=1)
        grippers = gripper_states_from(self.model, self.layout, self.cfg.robot.end_effectors, link_T, robot,
                                       np.asarray(q, dtype=np.float64)[None], self.cfg.robot.joints)
        T_cam = link_T[self.mount.link][0] @ self.mount.T_link_frame
        h, w = depth_mm.shape
        row = {"encoding": "16UC1", "width": w, "height": h, "step": 2 * w,
               "data": np.ascontiguousarray(depth_mm, dtype="<u2").tobytes()}
        depth = decode_depth(row, self.depth_scale, f"{self.episode} step {frame_index}")
        seg = segmentation

        def seg_fn() -> np.ndarray:
            return seg

        dets = self.detector.detect(DetectorInput(self.episode, self.camera, frame_index, 0, w, h, None, seg_fn))
        dets, _ = filter_detections(dets, w, h, g.classes, g.min_score, g.min_scores, g.nms_iou)
        fg = frame_graph(self.layout, robot[0], True, T_cam, self.K, depth, dets, g, grippers, 0, self.tracker,
                         frame_index / CONTROL_FPS, image_height=h)
        held: list[str | None] = [None] * len(self.layout.end_effector_nodes)
        for o in fg.objects:
            if o.held is not None:
                held[o.held] = o.row["label"]
        return LiveGraph(
            np.asarray(fg.positions, dtype=np.float32).reshape(-1, 3),
            fg.types,
            fg.labels,
            np.asarray(fg.valid, dtype=bool),
            np.asarray(fg.edges, dtype=np.int64).reshape(-1, 2),
            tuple(held),
        )
