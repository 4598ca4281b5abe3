"""What the shards of a set of episodes hold per camera (checked to agree across episodes), and the
per-episode record the builder fills."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq

from annotator import artifacts
from annotator.config import PipelineConfig
from annotator.errors import SchemaError, WorkdirError
from annotator.perception.images import RAW_DEPTH_ENCODINGS
from annotator.shards.columns import DEPTH_PNG, DEPTH_RAW, CameraPlan
from annotator.shards.stats import WeightedValues
from annotator.workdir import Workdir

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
PASSTHROUGH_RGB = ("jpeg", "jpg", "png")

@dataclass
class EpisodeRecord:
    episode: str
    index: int
    source_log: str
    task: str
    task_name: str
    variant: Any
    length: int = 0
    row_start: int = 0
    shard: str = ""
    frames_total: int = 0
    frames_dropped: dict[str, int] = field(default_factory=dict)
    state_values: WeightedValues | None = None
    action_values: WeightedValues | None = None


def stream_path(work: Workdir, episode: str, stream: str) -> Path:
    return artifacts.stream_path(work, episode, stream)


def _first_row(path: Path, columns: list[str]) -> dict[str, Any] | None:
    pf = pq.ParquetFile(path)
    if pf.metadata.num_rows == 0:
        return None
    rg = pf.read_row_group(0, columns=columns).slice(0, 1).to_pylist()
    return rg[0] if rg else None


def plan_cameras(work: Workdir, cfg: PipelineConfig, episodes: list[str]) -> list[CameraPlan]:
    """Each camera's encodings and sizes, checked to be the same in every episode."""
    plans = []
    for name, cam in cfg.cameras.items():
        seen: dict[str, tuple[Any, ...]] = {}
        for ep in episodes:
            rgb = stream_path(work, ep, f"{name}.rgb")
            if not rgb.is_file():
                raise WorkdirError(
                    f"{rgb}: missing; camera '{name}' ({cam.rgb}) was not ingested for episode '{ep}'"
                )
            first = _first_row(rgb, ["encoding", "width", "height"])
            rgb_key = (first["encoding"].lower(), first["width"], first["height"]) if first else None
            depth_key: tuple[Any, ...] | None = None
            dpath = stream_path(work, ep, f"{name}.depth")
            if cam.depth and dpath.is_file():
                d = _first_row(dpath, ["encoding", "width", "height", "data"])
                if d is not None:
                    enc = d["encoding"].lower()
                    if enc in RAW_DEPTH_ENCODINGS:
                        depth_key = (DEPTH_RAW, d["height"], d["width"])
                    elif enc in ("png", "compresseddepth") or PNG_MAGIC in (d["data"] or b"")[:64]:
                        depth_key = (DEPTH_PNG, d["height"], d["width"])
                    else:
                        raise SchemaError(
                            f"{dpath}: depth encoding '{d['encoding']}' of camera '{name}' is not "
                            "supported (16UC1, mono16, 32FC1 or PNG)"
                        )
            for key, val in (("rgb", rgb_key), ("depth", depth_key)):
                if val is None:
                    continue
                if key in seen and seen[key] != val:
                    raise SchemaError(
                        f"{stream_path(work, ep, name + '.' + key)}: camera '{name}' {key} is {val} "
                        f"but an earlier episode had {seen[key]}; shard episodes of one setup together"
                    )
                seen.setdefault(key, val)
        if "rgb" not in seen:
            raise WorkdirError(f"camera '{name}' has no images in any episode; check [cameras.{name}] rgb")
        enc, w, h = seen["rgb"]
        rgb_encoding = enc if enc in PASSTHROUGH_RGB else "jpeg"
        dk = seen.get("depth")
        plans.append(
            CameraPlan(
                name=name,
                rgb_stream=f"{name}.rgb",
                depth_stream=f"{name}.depth" if dk else "",
                rgb_encoding="jpeg" if rgb_encoding == "jpg" else rgb_encoding,
                width=int(w),
                height=int(h),
                depth_encoding=dk[0] if dk else "",
                depth_shape=(int(dk[1]), int(dk[2])) if dk else None,
                depth_scale=cfg.cameras[name].depth_scale,
            )
        )
    return plans
