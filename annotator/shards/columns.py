"""The shard columns: their names, the per-camera columns' Arrow types, and the Parquet writer options.

The one home of every shard column name. Everything that reads or writes shards (the builder,
``validate``, ``train/``, ``view/``, exports) imports the names from here instead of typing them out.
The fixed fields' Arrow types and descriptions are in ``schemas/shard.json`` (loaded by ``schemas``);
the per-camera columns, added after them in ``[cameras]`` order, are typed by ``shard_schema``.
Names follow LeRobot's where one exists (``observation.state``, ``action``,
``observation.images.<camera>``, ``timestamp``, ``frame_index``, ``episode_index``, ``index``,
``task_index``).
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import pyarrow as pa
import pyarrow.parquet as pq

if TYPE_CHECKING:
    from annotator.config import PipelineConfig

SCHEMA_NAME = "shard"
# Schema metadata keys of every shard file.
ANNOTATOR_VERSION_KEY = b"graphcot.annotator_version"
PIPELINE_HASH_KEY = b"graphcot.pipeline_hash"

# -------------------------------------------------------------------------- fixed columns (schemas/shard.json)
EPISODE_INDEX = "episode_index"
FRAME_INDEX = "frame_index"
INDEX = "index"
TIMESTAMP = "timestamp"  # seconds from the episode's first reference frame
TASK_INDEX = "task_index"
TASK = "task"
STAMP_NS = "stamp_ns"
OBSERVATION_STATE = "observation.state"
ACTION = "action"
ACTION_IS_PAD = "action_is_pad"
GRAPH_NODE_POSITIONS = "graph.node_positions"
GRAPH_NODE_TYPES = "graph.node_types"
GRAPH_NODE_LABELS = "graph.node_labels"
GRAPH_EDGE_INDEX = "graph.edge_index"
GRAPH_NODE_VALID = "graph.node_valid"
DETECTIONS = "detections"
COT_TEXT = "cot.text"
COT_JSON = "cot.json"

# The graph table's columns (graph/graph.parquet) and the shard columns they become, in shard order.
FROM_GRAPH = (
    ("node_positions", GRAPH_NODE_POSITIONS),
    ("node_types", GRAPH_NODE_TYPES),
    ("node_labels", GRAPH_NODE_LABELS),
    ("edge_index", GRAPH_EDGE_INDEX),
    ("node_valid", GRAPH_NODE_VALID),
    ("detections", DETECTIONS),
)

# -------------------------------------------------------------------------- per-camera columns
IMAGE_PREFIX = "observation.images."
DEPTH_PREFIX = "observation.depth."
EXTRINSICS_PREFIX = "observation.extrinsics."

# Depth column encodings (field metadata ``encoding`` and info.json cameras.<c>.depth.encoding).
DEPTH_RAW = "raw-u16le"  # the uint16 mm array's bytes, row-major; the Parquet column is zstd-compressed
DEPTH_PNG = "png"  # the source's 16-bit PNG bytes, as logged


def image_column(camera: str) -> str:
    """``observation.images.<camera>``: JPEG/PNG bytes as logged (null where the frame has none)."""
    return f"{IMAGE_PREFIX}{camera}"


def depth_column(camera: str) -> str:
    """``observation.depth.<camera>``: uint16 millimetres, DEPTH_RAW or DEPTH_PNG (null where none)."""
    return f"{DEPTH_PREFIX}{camera}"


def extrinsics_column(camera: str) -> str:
    """``observation.extrinsics.<camera>``: T_base_cam, row-major 4x4 float64 (null where unknown)."""
    return f"{EXTRINSICS_PREFIX}{camera}"


@dataclass(frozen=True)
class CameraPlan:
    """One camera's shard columns: its streams, encodings and sizes (``plan.plan_cameras``)."""

    name: str
    rgb_stream: str
    depth_stream: str  # "" when no depth
    rgb_encoding: str
    width: int
    height: int
    depth_encoding: str  # DEPTH_RAW | DEPTH_PNG | ""
    depth_shape: tuple[int, int] | None
    depth_scale: float



def shard_schema(cfg: PipelineConfig, cameras: list[CameraPlan], pipeline_hash: str) -> pa.Schema:
    """schemas/shard.json's fields, then each camera's image, depth and extrinsics columns."""
    import annotator
    from annotator import schemas

    extra = []
    for c in cameras:
        extra.append(
            pa.field(
                image_column(c.name),
                pa.binary(),
                nullable=True,
                metadata={"encoding": c.rgb_encoding, "shape": json.dumps([c.height, c.width, 3])},
            )
        )
        if c.depth_encoding:
            extra.append(
                pa.field(
                    depth_column(c.name),
                    pa.binary(),
                    nullable=True,
                    metadata={
                        "encoding": c.depth_encoding,
                        "dtype": "uint16",
                        "unit": "mm",
                        "shape": json.dumps(list(c.depth_shape or ())),
                    },
                )
            )
        extra.append(
            pa.field(
                extrinsics_column(c.name),
                pa.list_(pa.float64(), 16),
                nullable=True,
                metadata={"meaning": "T_base_cam, row-major 4x4"},
            )
        )
    base = schemas.schema(SCHEMA_NAME, extra)
    meta = dict(base.metadata or {})
    meta[ANNOTATOR_VERSION_KEY] = annotator.__version__.encode()
    meta[PIPELINE_HASH_KEY] = pipeline_hash.encode()
    return base.with_metadata(meta)


def _leaf_paths(schema: pa.Schema) -> list[str]:
    buf = io.BytesIO()
    pq.write_table(schema.empty_table(), buf)
    md = pq.read_metadata(io.BytesIO(buf.getvalue()))
    return [md.schema.column(i).path for i in range(md.num_columns)]


def writer_options(schema: pa.Schema, cfg: PipelineConfig) -> dict[str, Any]:
    """zstd everywhere except the JPEG/PNG columns (they do not compress further)."""
    encoded = {f.name for f in schema if f.name.startswith(IMAGE_PREFIX)}
    encoded |= {
        f.name
        for f in schema
        if f.name.startswith(DEPTH_PREFIX)
        and (f.metadata or {}).get(b"encoding") == DEPTH_PNG.encode()
    }
    compression = {p: ("none" if p in encoded else "zstd") for p in _leaf_paths(schema)}
    return {
        "compression": compression,
        "compression_level": {p: cfg.shard.zstd_level for p, c in compression.items() if c == "zstd"},
        "use_dictionary": [TASK],
        "write_statistics": [EPISODE_INDEX, FRAME_INDEX, INDEX, STAMP_NS, TIMESTAMP],
    }
