"""Reading our shard folder, and the small LeRobot files and Arrow columns the exporter writes."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from annotator.errors import ExportError
from annotator.lerobot import features as F

# ----------------------------------------------------------------------------- reading the shards


def read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as err:
        raise ExportError(
            f"{path}: missing; pass a shard folder written by 'annotate shard' or 'run'"
        ) from err
    except json.JSONDecodeError as err:
        raise ExportError(f"{path}: not valid JSON ({err.msg}); rebuild the shards") from err


@dataclass(frozen=True)
class ShardFolder:
    root: Path
    info: dict[str, Any]
    episodes: list[dict[str, Any]]

    @staticmethod
    def open(root: Path) -> ShardFolder:
        root = Path(root)
        if not root.is_dir():
            raise ExportError(f"{root}: no such shard folder; pass the --out of 'annotate shard' or 'run'")
        info = read_json(root / "meta" / "info.json")
        if not isinstance(info, dict) or info.get("schema", {}).get("name") != "shard":
            raise ExportError(
                f"{root}/meta/info.json: not a shard folder's info (schema name is not 'shard')"
            )
        lines = (
            (root / "meta" / "episodes.jsonl").read_text(encoding="utf-8").splitlines()
            if (root / "meta" / "episodes.jsonl").is_file()
            else []
        )
        episodes = [json.loads(x) for x in lines if x.strip()]
        if not episodes:
            raise ExportError(f"{root}/meta/episodes.jsonl: no episodes; nothing to export")
        return ShardFolder(root, info, episodes)

    def read_episode(self, ep: dict[str, Any], columns: list[str] | None = None) -> Any:
        import pyarrow.parquet as pq

        path = self.root / ep["shard"]
        try:
            t = pq.read_table(path, columns=columns, filters=[(F.S_EPISODE, "=", int(ep["episode_index"]))])
        except (OSError, ValueError) as err:
            raise ExportError(f"{path}: unreadable shard file ({err}); rebuild the shards") from err
        if t.num_rows != int(ep["length"]):
            raise ExportError(
                f"{path}: episode {ep['episode_index']} has {t.num_rows} rows, episodes.jsonl says "
                f"{ep['length']}; rebuild the shards"
            )
        return t


def graph_slots(shards: ShardFolder) -> F.GraphSlots:
    def frames() -> Any:
        for ep in shards.episodes:
            t = shards.read_episode(ep, [F.S_NODE_TYPES, F.S_NODE_LABELS, F.S_EDGES])
            for types, labels, edges in zip(
                t[F.S_NODE_TYPES].to_pylist(),
                t[F.S_NODE_LABELS].to_pylist(),
                t[F.S_EDGES].to_pylist(),
                strict=True,
            ):
                yield types, labels, len(edges)

    return F.GraphSlots.build(frames())


def camera_names(shards: ShardFolder, renames: tuple[tuple[str, str], ...]) -> dict[str, str]:
    """exported name -> shard camera, in the shards' camera order."""
    cams = list(shards.info.get("cameras", {}))
    rename = dict(renames)
    unknown = sorted(set(rename) - set(cams))
    if unknown:
        raise ExportError(
            f"--rename {unknown[0]}=...: no camera '{unknown[0]}' in {shards.root} "
            f"(cameras: {', '.join(cams)})"
        )
    out = {rename.get(c, c): c for c in cams}
    if len(out) != len(cams):
        raise ExportError(f"--rename: two cameras get one name ({', '.join(rename.values())})")
    return out


# ----------------------------------------------------------------------------- arrow columns


def nested(arr: np.ndarray) -> Any:
    """(n, d1[, d2]) numpy -> fixed_size_list columns (what LeRobot's Sequence / Array2D read)."""
    import pyarrow as pa

    flat: Any = pa.array(np.ascontiguousarray(arr).reshape(-1))
    for size in reversed(arr.shape[1:]):
        flat = pa.FixedSizeListArray.from_arrays(flat, int(size))
    return flat


def depth_image(data: bytes | None, spec: dict[str, Any], where: str) -> np.ndarray:
    h, w = (int(v) for v in spec["shape"])
    if data is None:
        return np.zeros((h, w), dtype=np.uint16)
    if spec.get("encoding") == F.S_DEPTH_RAW:
        a = np.frombuffer(data, dtype="<u2")
        if a.size != h * w:
            raise ExportError(
                f"{where}: a depth image of {a.size} pixels, expected {h}x{w}; rebuild the shards"
            )
        return a.reshape(h, w).astype(np.uint16)
    import cv2

    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None or img.dtype != np.uint16 or img.shape[:2] != (h, w):
        raise ExportError(f"{where}: a depth PNG that is not {h}x{w} uint16; rebuild the shards")
    return img


def write_tasks_parquet(path: Path, tasks: list[str]) -> None:
    """meta/tasks.parquet: LeRobot reads it with pandas, the task string as the index."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [
            {
                "name": None,
                "field_name": None,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": {"encoding": "UTF-8"},
            }
        ],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": "task",
                "field_name": "task",
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],
        "attributes": {},
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.3.3",
    }
    schema = pa.schema(
        [("task_index", pa.int64()), ("task", pa.string())], metadata={"pandas": json.dumps(pandas_meta)}
    )
    table = pa.Table.from_arrays(
        [pa.array(range(len(tasks)), pa.int64()), pa.array(tasks, pa.string())], schema=schema
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)


def write_jsonl(path: Path, rows: list[dict[str, Any]]) -> None:
    path.write_text(
        "".join(json.dumps(r, sort_keys=True, allow_nan=False) + "\n" for r in rows), encoding="utf-8"
    )
