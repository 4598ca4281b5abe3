"""Accuracy of the graph's object nodes against the simulator's true object poses.

Ground truth: ``/sim/truth/object_poses`` (PoseArray in ``metadata.objects`` order, base frame), matched
to each frame by the align stage (``truth_object_poses.row``). For every frame and label, the object
node of that label nearest to the true centre is matched; other nodes of the label (false positives)
are counted, not scored. An object is *moving* at a frame when its true centre moves faster than
``MOVING_M_PER_S`` (being carried), else *resting*.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from annotator import artifacts
from annotator.errors import WorkdirError

MOVING_M_PER_S = 0.01


@dataclass(frozen=True)
class ObjectError:
    frame_index: int
    label: str
    error_m: float  # NaN when the matched node is invalid
    valid: bool
    moving: bool


@dataclass(frozen=True)
class Evaluation:
    errors: list[ObjectError]
    missed: int  # (frame, object) pairs visible to no node (no detection of that label)
    unmatched_nodes: int  # extra nodes of a label (false positives, duplicates)

    def summary(self, moving: bool | None = None) -> dict[str, float]:
        e = np.array([x.error_m for x in self.errors if x.valid and (moving is None or x.moving == moving)])
        invalid = sum(1 for x in self.errors if not x.valid and (moving is None or x.moving == moving))
        if e.size == 0:
            return {"n": 0, "median_mm": float("nan"), "p95_mm": float("nan"), "invalid": invalid}
        return {"n": int(e.size), "median_mm": float(np.median(e) * 1000), "p95_mm": float(np.percentile(e, 95) * 1000),
                "invalid": invalid}


def true_object_centres(work: Any, episode: str) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray]:
    """(labels, frame_index (F,), positions (F, O, 3) NaN where unmatched, speed (F, O) m/s)."""
    import pyarrow.parquet as pq

    from annotator.workdir import read_json

    ingest = work.require(episode, "ingest")
    align = work.require(episode, "align")
    meta = read_json(ingest / artifacts.METADATA_FILE)
    objects = (meta.get("sim") or {}).get("objects")
    if not objects:
        raise WorkdirError(f"{ingest / artifacts.METADATA_FILE}: no sim objects; accuracy needs a simulated episode")
    labels = [o["label"] for o in objects]
    frames = pq.read_table(align / artifacts.FRAMES_FILE, columns=["frame_index", "stamp_ns", "truth_object_poses.row"])
    rows = frames.column("truth_object_poses.row").fill_null(-1).to_numpy(zero_copy_only=False)
    poses = pq.read_table(artifacts.stream_path(work, episode, "truth_object_poses"), columns=["stamp_ns", "position"])
    pos_all = poses.column("position").to_pylist()
    stamps = poses.column("stamp_ns").to_numpy()
    n = frames.num_rows
    P = np.full((n, len(labels), 3), np.nan)
    T = np.full(n, np.nan)
    for f, r in enumerate(rows):
        if r >= 0:
            P[f] = np.asarray(pos_all[r], dtype=np.float64)[: len(labels)]
            T[f] = stamps[r] * 1e-9
    speed = np.zeros((n, len(labels)))
    if n > 2:
        dt = (T[2:] - T[:-2])[:, None]
        with np.errstate(invalid="ignore", divide="ignore"):
            speed[1:-1] = np.linalg.norm(P[2:] - P[:-2], axis=2) / dt
        speed[0], speed[-1] = speed[1], speed[-2]
    return labels, frames.column("frame_index").to_numpy(), P, np.nan_to_num(speed)


def evaluate_objects(work: Any, episode: str) -> Evaluation:
    """Match each frame's object nodes to the true centres (graph stage output needed)."""
    labels, frame_index, P, speed = true_object_centres(work, episode)
    g = artifacts.read_graph(work.require(episode, "graph") / artifacts.GRAPH_FILE)
    pos = g.column("node_positions").to_pylist()
    types = g.column("node_types").to_pylist()
    lab = g.column("node_labels").to_pylist()
    val = g.column("node_valid").to_pylist()
    errors: list[ObjectError] = []
    missed = unmatched = 0
    for f in range(g.num_rows):
        nodes = [k for k, t in enumerate(types[f]) if t == "object"]
        for o, label in enumerate(labels):
            truth = P[f, o]
            if not np.isfinite(truth).all():
                continue
            mine = [k for k in nodes if lab[f][k] == label]
            if not mine:
                missed += 1
                continue
            d = np.array([np.linalg.norm(np.asarray(pos[f][k]) - truth) if val[f][k] else np.inf for k in mine])
            k = int(np.argmin(d))
            unmatched += len(mine) - 1
            ok = bool(np.isfinite(d[k]))
            errors.append(ObjectError(int(frame_index[f]), label, float(d[k]) if ok else float("nan"), ok,
                                      bool(speed[f, o] >= MOVING_M_PER_S)))
    return Evaluation(errors, missed, unmatched)
