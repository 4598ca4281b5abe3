"""Typed per-frame views of what the cot stage reads: the graph table and the frame table.

Everything the CoT says is grounded in these views (detections, end-effector nodes, joint state);
the simulator's truth (ingest/metadata.json) is never read here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from annotator.config import PipelineConfig
from annotator.errors import ConfigError, SchemaError

Vec3 = tuple[float, float, float]
_GRAPH_COLUMNS = ("frame_index", "node_types", "node_labels", "node_valid", "node_positions", "detections")
_FRAME_COLUMNS = ("frame_index", "state", "state.valid")
Box = tuple[float, float, float, float]


@dataclass(frozen=True)
class GraphDetection:
    label: str
    score: float
    # xyxy pixels in the graph camera's image, None when the table has none.
    bbox: Box | None
    # The back-projected point in the base frame; None when the graph marked it invalid.
    point_base: Vec3 | None


@dataclass(frozen=True)
class FrameView:
    frame_index: int
    detections: tuple[GraphDetection, ...]
    # End-effector positions in the base frame, one per arm (None if the node is invalid).
    end_effectors: tuple[Vec3 | None, ...]

    def best(self, label: str) -> GraphDetection | None:
        """The highest-scoring detection with ``label`` (the first one on a tie)."""
        found: GraphDetection | None = None
        for d in self.detections:
            if d.label == label and (found is None or d.score > found.score):
                found = d
        return found

    def labels(self) -> list[str]:
        """Detected labels in detection order, each once."""
        return list(dict.fromkeys(d.label for d in self.detections))


@dataclass(frozen=True)
class Arm:
    # "left" / "right" (or whatever [cot] arms says).
    name: str
    # The end-effector link ([robot] end_effectors).
    end_effector: str
    # The gripper joint's name and its index in the state vector.
    gripper_joint: str
    gripper_index: int
    # Indices of this arm's other joints in the state vector (the ones whose name starts like the arm).
    joint_indices: tuple[int, ...]
    # [robot] grippers: the joint's value fully open and fully closed (NaN: not configured, the joint is
    # read in metres against [cot] gripper_closed_below_m / gripper_open_above_m).
    open_value: float = float("nan")
    closed_value: float = float("nan")


@dataclass(frozen=True)
class CotInputs:
    episode: str
    frames: tuple[FrameView, ...]
    # (n_frames, J) float64 joint state in [robot] joints order; NaN where the frame table has none.
    state: np.ndarray
    joint_names: tuple[str, ...]
    arms: tuple[Arm, ...]

    @property
    def n_frames(self) -> int:
        return len(self.frames)

    def gripper(self, arm: int) -> np.ndarray:
        return np.asarray(self.state[:, self.arms[arm].gripper_index], dtype=np.float64)


def resolve_arms(cfg: PipelineConfig) -> tuple[Arm, ...]:
    """The arms: names, end effectors and gripper joints, from [cot] arms/gripper_joints or inferred."""
    where = f"{cfg.source}: [cot]"
    ees = cfg.robot.end_effectors
    joints = cfg.robot.joints
    names = cfg.cot.arms or tuple(ee.split("_", 1)[0] for ee in ees)
    if len(names) != len(ees) or len(set(names)) != len(names):
        raise ConfigError(f"{where} arms: need one distinct name per [robot] end_effectors entry ({', '.join(ees)})")
    if cfg.robot.grippers:
        grippers = tuple(g.joint for g in cfg.robot.grippers)
    elif cfg.cot.gripper_joints:
        grippers = cfg.cot.gripper_joints
        if len(grippers) != len(ees):
            raise ConfigError(f"{where} gripper_joints: need one per [robot] end_effectors entry ({', '.join(ees)})")
        for g in grippers:
            if g not in joints:
                raise ConfigError(f"{where} gripper_joints: joint '{g}' is not in [robot] joints")
    else:
        found = []
        for name in names:
            cands = [j for j in joints if j.startswith(name) and ("finger" in j or "gripper" in j)]
            if not cands:
                raise ConfigError(
                    f"{where} gripper_joints: no joint of arm '{name}' in [robot] joints has 'finger' or "
                    f"'gripper' in its name; set [robot] grippers (joint, open, closed) or [cot] gripper_joints"
                )
            found.append(cands[0])
        grippers = tuple(found)
    arms = []
    for i, (name, ee, g) in enumerate(zip(names, ees, grippers, strict=True)):
        idx = tuple(k for k, j in enumerate(joints) if j.startswith(name) and j != g)
        conf = cfg.robot.grippers[i] if cfg.robot.grippers else None
        arms.append(Arm(name, ee, g, joints.index(g), idx, *((conf.open, conf.closed) if conf else ())))
    return tuple(arms)


def _vec(value: Any, n: int) -> tuple[float, ...] | None:
    if value is None:
        return None
    out = tuple(float(v) for v in value)
    if len(out) != n or not all(math.isfinite(v) for v in out):
        return None
    return out


def _column(table: Any, name: str, path: Path) -> list[Any]:
    if name not in table.schema.names:
        raise SchemaError(f"{path}: column '{name}' is missing; rerun the stage that writes it")
    return list(table.column(name).to_pylist())


def load_inputs(episode: str, graph_path: Path, frames_path: Path, cfg: PipelineConfig) -> CotInputs:
    """Read graph/graph.parquet and align/frames.parquet into typed views (one per graph row)."""
    import pyarrow.parquet as pq

    arms = resolve_arms(cfg)
    graph = pq.read_table(graph_path, columns=[c for c in _GRAPH_COLUMNS if c in pq.read_schema(graph_path).names])
    frames = pq.read_table(frames_path, columns=[c for c in _FRAME_COLUMNS if c in pq.read_schema(frames_path).names])
    g_index = [int(v) for v in _column(graph, "frame_index", graph_path)]
    f_index = [int(v) for v in _column(frames, "frame_index", frames_path)]
    if g_index != list(range(len(g_index))):
        raise SchemaError(f"{graph_path}: frame_index is not 0..N-1 in order; rerun 'annotate graph --force'")
    if f_index[: len(g_index)] != g_index:
        raise SchemaError(
            f"{graph_path}: frame_index does not match {frames_path}; rerun 'annotate graph --force'"
        )
    types = _column(graph, "node_types", graph_path)
    labels = _column(graph, "node_labels", graph_path)
    valid = _column(graph, "node_valid", graph_path)
    positions = _column(graph, "node_positions", graph_path)
    dets = _column(graph, "detections", graph_path)

    classes = set(cfg.graph.classes)
    views = []
    for row, fi in enumerate(g_index):
        ee_pos: list[Vec3 | None] = []
        ee_rows = [i for i, t in enumerate(types[row]) if t == "end_effector"]
        by_label = {labels[row][i]: i for i in ee_rows}
        for k, arm in enumerate(arms):
            i = by_label.get(arm.end_effector, ee_rows[k] if k < len(ee_rows) else None)
            if i is None:
                raise SchemaError(
                    f"{graph_path}: frame {fi} has no end_effector node '{arm.end_effector}'; check [robot] "
                    f"end_effectors and rerun 'annotate graph --force'"
                )
            p = _vec(positions[row][i], 3) if valid[row][i] else None
            ee_pos.append(p)  # type: ignore[arg-type]
        detections = []
        for d in dets[row] or []:
            if classes and str(d["label"]) not in classes:
                continue  # not an object of the task (e.g. a gripper link)
            ok = bool(d.get("valid", True))
            detections.append(
                GraphDetection(
                    label=str(d["label"]),
                    score=float(d.get("score") or 0.0),
                    bbox=_vec(d.get("bbox"), 4),  # type: ignore[arg-type]
                    point_base=_vec(d.get("point_base"), 3) if ok else None,  # type: ignore[arg-type]
                )
            )
        views.append(FrameView(fi, tuple(detections), tuple(ee_pos)))

    state_col = _column(frames, "state", frames_path)[: len(g_index)]
    state_ok = (
        _column(frames, "state.valid", frames_path)[: len(g_index)]
        if "state.valid" in frames.schema.names
        else [True] * len(g_index)
    )
    n_joints = len(cfg.robot.joints)
    state = np.full((len(g_index), n_joints), np.nan)
    for i, (s, ok) in enumerate(zip(state_col, state_ok, strict=True)):
        if s is None or not ok:
            continue
        if len(s) != n_joints:
            raise SchemaError(
                f"{frames_path}: state has {len(s)} values at frame {i}, [robot] joints has {n_joints}; "
                f"rerun 'annotate align --force'"
            )
        state[i] = np.asarray(s, dtype=np.float64)
    return CotInputs(episode, tuple(views), state, tuple(cfg.robot.joints), arms)
