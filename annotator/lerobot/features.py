"""What our shards become in a LeRobot dataset: feature names, declarations and per-frame columns.

docs/lerobot.md has the table. In short, per frame (LeRobot row):

- LeRobot's own: ``observation.state`` (the shards', exactly), ``action`` (the command *at* this frame, so
  that LeRobot's ``action`` at t+1..t+H is our row t's chunk), ``observation.images.<camera>`` (video),
  ``timestamp`` = frame_index / fps on contiguous frame indices, ``frame_index``, ``episode_index``,
  ``index``, ``task_index``.
- Ours, named so that LeRobot's ``dataset_to_policy_features`` does not take them for policy inputs
  (it makes every ``observation*`` key a STATE and every ``action*`` key an ACTION): ``stamp_ns`` (the
  true reference stamp), ``source_frame_index`` (our align frame index), ``command_valid``,
  ``graph.node_positions`` [S, 3] / ``graph.node_mask`` / ``graph.node_valid`` [S] over a fixed list of
  S node slots (their types and labels in ``info.json`` ``graphcot.graph.slots``), ``graph.edge_index``
  [E, 2] (slot indices, -1 padded) / ``graph.edge_mask`` [E], ``graph.detections`` (JSON), ``cot.text``,
  ``cot.json``, ``cot.feasibility`` (strings), ``depth.<camera>`` [H, W] uint16 mm (lossless, not video:
  LeRobot's depth video quantises to 12 bits), ``extrinsics.<camera>`` [4, 4] float64 T_base_cam,
  ``image_missing.<camera>`` (the shard had no image there: the previous frame was repeated).
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from annotator.shards import columns as C

# The shard columns read here (docs/shards.md; names from their one home, shards/columns.py).
S_EPISODE = C.EPISODE_INDEX
S_FRAME = C.FRAME_INDEX
S_STAMP = C.STAMP_NS
S_TASK_INDEX = C.TASK_INDEX
S_STATE = C.OBSERVATION_STATE
S_ACTION = C.ACTION
S_ACTION_PAD = C.ACTION_IS_PAD
S_NODE_POS = C.GRAPH_NODE_POSITIONS
S_NODE_TYPES = C.GRAPH_NODE_TYPES
S_NODE_LABELS = C.GRAPH_NODE_LABELS
S_NODE_VALID = C.GRAPH_NODE_VALID
S_EDGES = C.GRAPH_EDGE_INDEX
S_DETECTIONS = C.DETECTIONS
S_COT_TEXT = C.COT_TEXT
S_COT_JSON = C.COT_JSON
S_IMAGE = C.IMAGE_PREFIX
S_DEPTH = C.DEPTH_PREFIX
S_EXTRINSICS = C.EXTRINSICS_PREFIX
S_DEPTH_RAW = C.DEPTH_RAW

# LeRobot's columns.
STATE = "observation.state"
ACTION = "action"
IMAGE = "observation.images."
TIMESTAMP, FRAME_INDEX, EPISODE_INDEX, INDEX, TASK_INDEX = (
    "timestamp",
    "frame_index",
    "episode_index",
    "index",
    "task_index",
)
# Ours.
STAMP = "stamp_ns"
SOURCE_FRAME = "source_frame_index"
COMMAND_VALID = "command_valid"
NODE_POS = "graph.node_positions"
NODE_MASK = "graph.node_mask"
NODE_VALID = "graph.node_valid"
EDGES = "graph.edge_index"
EDGE_MASK = "graph.edge_mask"
DETECTIONS = "graph.detections"
COT_TEXT = "cot.text"
COT_JSON = "cot.json"
FEASIBILITY = "cot.feasibility"
DEPTH = "depth."
EXTRINSICS = "extrinsics."
IMAGE_MISSING = "image_missing."

# Every key of ours (a re-import of our own export replaces these and keeps all others).
OUR_FIXED = (
    STAMP,
    SOURCE_FRAME,
    COMMAND_VALID,
    NODE_POS,
    NODE_MASK,
    NODE_VALID,
    EDGES,
    EDGE_MASK,
    DETECTIONS,
    COT_TEXT,
    COT_JSON,
    FEASIBILITY,
)
OUR_PREFIXES = (DEPTH, EXTRINSICS, IMAGE_MISSING)
DEFAULT_KEYS = (TIMESTAMP, FRAME_INDEX, EPISODE_INDEX, INDEX, TASK_INDEX)


def is_ours(key: str) -> bool:
    return key in OUR_FIXED or key.startswith(OUR_PREFIXES)


@dataclass(frozen=True)
class GraphSlots:
    """The fixed node slots of a dataset: each (type, label, k) in order of first appearance (k counts
    repeats of one type and label within a frame), and the most edges of any frame."""

    slots: tuple[tuple[str, str, int], ...]
    max_edges: int

    @staticmethod
    def build(frames: Iterable[tuple[Sequence[str], Sequence[str], int]]) -> GraphSlots:
        order: dict[tuple[str, str, int], int] = {}
        max_edges = 0
        for types, labels, n_edges in frames:
            for key in frame_keys(types, labels):
                if key not in order:
                    order[key] = len(order)
            max_edges = max(max_edges, n_edges)
        return GraphSlots(tuple(order), max(max_edges, 1))

    @property
    def count(self) -> int:
        return max(len(self.slots), 1)

    def info(self) -> dict[str, Any]:
        return {
            "slots": [{"type": t, "label": lb, "repeat": k} for t, lb, k in self.slots],
            "node_types": [t for t, _, _ in self.slots],
            "node_labels": [lb for _, lb, _ in self.slots],
            "max_edges": self.max_edges,
            "padding": "graph.node_mask false: no node in that slot in this frame (position 0); "
            "graph.edge_mask false: padding (edge -1, -1)",
        }


def frame_keys(types: Sequence[str], labels: Sequence[str]) -> list[tuple[str, str, int]]:
    seen: dict[tuple[str, str], int] = {}
    out = []
    for t, lb in zip(types, labels, strict=True):
        k = seen.get((t, lb), 0)
        seen[(t, lb)] = k + 1
        out.append((str(t), str(lb), k))
    return out


def features(
    joints: Sequence[str],
    cameras: dict[str, dict[str, Any]],
    slots: GraphSlots,
    video_info: dict[str, dict[str, Any]],
    depth: bool,
    extra: dict[str, dict[str, Any]] | None = None,
) -> dict[str, dict[str, Any]]:
    """The ``features`` of ``info.json``. ``cameras``: exported name -> shard camera record (with
    ``width``, ``height``, ``depth``); ``video_info``: exported name -> the video ``info`` block."""
    joint_names = list(joints)
    f: dict[str, dict[str, Any]] = {
        STATE: {"dtype": "float32", "shape": [len(joint_names)], "names": joint_names},
        ACTION: {"dtype": "float32", "shape": [len(joint_names)], "names": joint_names},
    }
    for name, cam in cameras.items():
        f[IMAGE + name] = {
            "dtype": "video",
            "shape": [int(cam["height"]), int(cam["width"]), 3],
            "names": ["height", "width", "channels"],
            "info": video_info[name],
        }
    one = [1]
    f[STAMP] = {"dtype": "int64", "shape": one, "names": None}
    f[SOURCE_FRAME] = {"dtype": "int64", "shape": one, "names": None}
    f[COMMAND_VALID] = {"dtype": "bool", "shape": one, "names": None}
    s = slots.count
    f[NODE_POS] = {"dtype": "float32", "shape": [s, 3], "names": ["slot", "xyz"]}
    f[NODE_MASK] = {"dtype": "bool", "shape": [s], "names": None}
    f[NODE_VALID] = {"dtype": "bool", "shape": [s], "names": None}
    f[EDGES] = {"dtype": "int32", "shape": [slots.max_edges, 2], "names": ["edge", "from_to"]}
    f[EDGE_MASK] = {"dtype": "bool", "shape": [slots.max_edges], "names": None}
    for key in (DETECTIONS, COT_TEXT, COT_JSON, FEASIBILITY):
        f[key] = {"dtype": "string", "shape": one, "names": None}
    for name, cam in cameras.items():
        d = cam.get("depth")
        if depth and d:
            h, w = (int(v) for v in d["shape"])
            f[DEPTH + name] = {"dtype": "uint16", "shape": [h, w], "names": ["height", "width"]}
        f[EXTRINSICS + name] = {"dtype": "float64", "shape": [4, 4], "names": ["row", "col"]}
        f[IMAGE_MISSING + name] = {"dtype": "bool", "shape": one, "names": None}
    f.update(extra or {})  # a source LeRobot dataset's own features (carry.py)
    for key in DEFAULT_KEYS:
        f[key] = {"dtype": "float32" if key == TIMESTAMP else "int64", "shape": one, "names": None}
    return f


# ----------------------------------------------------------------------------- per-episode columns


def per_frame_action(
    state: np.ndarray, chunks: np.ndarray, pads: np.ndarray, frames: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The command at each row from the rows' chunks: row r's command is entry ``f_r - f_{r-1} - 1`` of
    row r-1's chunk (the chunk holds the commands at the next H align frames). The first row's command
    is not in the shards: its state stands in, with ``command_valid`` false."""
    n, horizon = chunks.shape[0], chunks.shape[1]
    action = np.empty_like(state)
    valid = np.zeros(n, dtype=bool)
    if n:
        action[0] = state[0]
    for r in range(1, n):
        k = int(frames[r] - frames[r - 1] - 1)
        if 0 <= k < horizon:
            action[r] = chunks[r - 1, k]
            valid[r] = not bool(pads[r - 1, k])
        else:  # a skip longer than the horizon: the command is not in the shards
            action[r] = state[r]
    return action, valid


def graph_columns(
    types: list[list[str]],
    labels: list[list[str]],
    positions: list[Any],
    valid: list[list[bool]],
    edges: list[Any],
    slots: GraphSlots,
) -> tuple[Any, ...]:
    """(positions [n,S,3], node mask [n,S], node valid [n,S], edges [n,E,2], edge mask [n,E], per-row
    node -> slot maps) of one episode's graph columns."""
    index = {key: i for i, key in enumerate(slots.slots)}
    n, s, e = len(types), slots.count, slots.max_edges
    pos = np.zeros((n, s, 3), dtype=np.float32)
    mask = np.zeros((n, s), dtype=bool)
    val = np.zeros((n, s), dtype=bool)
    edge = np.full((n, e, 2), -1, dtype=np.int32)
    emask = np.zeros((n, e), dtype=bool)
    slot_maps: list[np.ndarray] = []
    for r in range(n):
        where = np.array([index[k] for k in frame_keys(types[r], labels[r])], dtype=np.int64)
        slot_maps.append(where)
        if len(where):
            pos[r, where] = np.asarray(positions[r], dtype=np.float32).reshape(-1, 3)
            mask[r, where] = True
            val[r, where] = np.asarray(valid[r], dtype=bool)
        ed = np.asarray(edges[r], dtype=np.int64).reshape(-1, 2)
        if len(ed):
            edge[r, : len(ed)] = where[ed]
            emask[r, : len(ed)] = True
    return pos, mask, val, edge, emask, slot_maps


def remap_detections(dets: list[dict[str, Any]], where: np.ndarray) -> str:
    """The frame's detections as JSON, ``node`` as a slot index (-1 when the detection made no node)."""
    out = []
    for d in dets:
        d = dict(d)
        node = d.get("node")
        if isinstance(node, int) and 0 <= node < len(where):
            d["node"] = int(where[node])
        out.append(_finite(d))
    return json.dumps(out, sort_keys=True, separators=(",", ":"), allow_nan=False, default=_plain)


def _finite(o: Any) -> Any:
    """NaN / inf (an invalid depth) as null: strict JSON."""
    if isinstance(o, float) and not np.isfinite(o):
        return None
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_finite(v) for v in o]
    return o


def _plain(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o).__name__)


def feasibility_of(cot_json: str) -> str:
    try:
        rec = json.loads(cot_json)
    except json.JSONDecodeError:
        return ""
    v = rec.get("feasibility", "") if isinstance(rec, dict) else ""
    return v if isinstance(v, str) else json.dumps(v, sort_keys=True)


def count_gaps(stamps: np.ndarray, frames: np.ndarray, fps: float) -> tuple[int, int]:
    """(gaps, missing frames) between consecutive rows: a stamp step over 1.5 periods or a frame index
    step over 1."""
    if len(stamps) < 2:
        return 0, 0
    period = 1e9 / fps
    dt = np.diff(stamps.astype(np.int64)).astype(np.float64)
    by_time = np.maximum(np.rint(dt / period).astype(np.int64) - 1, 0)
    by_index = np.maximum(np.diff(frames.astype(np.int64)) - 1, 0)
    missing = np.maximum(by_time, by_index)
    return int((missing > 0).sum()), int(missing.sum())
