"""``annotate export --format lerobot``: a shard folder -> a LeRobot v3.0 or v2.1 dataset folder.

``export_lerobot(ExportOptions(...)) -> ExportReport``. The contract (lerobot 0.6.1's loader; v2.1 as
lerobot <= 0.3 and openpi read it, and as lerobot's ``convert_dataset_v21_to_v30`` takes it) and the
choices (clock, actions, graph slots, depth) are in docs/lerobot.md; the features in ``features.py``.

- v3.0: ``data/chunk-000/file-000.parquet`` and ``videos/<key>/chunk-000/file-000.mp4`` hold every
  episode back to back (per-episode row ranges and video offsets in ``meta/episodes/chunk-000/
  file-000.parquet``), ``meta/tasks.parquet``, ``meta/stats.json``, ``meta/info.json``.
- v2.1: ``data/chunk-XXX/episode_XXXXXX.parquet``, ``videos/chunk-XXX/<key>/episode_XXXXXX.mp4``,
  ``meta/episodes.jsonl``, ``meta/tasks.jsonl``, ``meta/episodes_stats.jsonl``, ``meta/stats.json``,
  ``meta/info.json``.

The folder is written as a hidden sibling and renamed into place (``workdir.atomic_dir``); reruns give
byte-identical files (sorted JSON, deterministic encoders, nothing from the clock).
"""

from __future__ import annotations

import json
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from annotator.errors import ExportError
from annotator.lerobot import features as F
from annotator.lerobot.carry import Carry
from annotator.lerobot.shardio import (
    ShardFolder,
    camera_names,
    depth_image,
    graph_slots,
    nested,
    write_jsonl,
    write_tasks_parquet,
)
from annotator.lerobot.stats import ImageHistogram, flat_columns, vector_stats
from annotator.lerobot.video import ENCODERS, VideoSpec, VideoWriter, decode_image
from annotator.workdir import atomic_dir, dumps_json

Version = Literal["v3.0", "v2.1"]
VERSIONS = ("v3.0", "v2.1")
CHUNKS_SIZE = 1000
V3_DATA = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
V3_VIDEO = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
V21_DATA = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
V21_VIDEO = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
NAME_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$")


@dataclass(frozen=True)
class ExportOptions:
    shards: Path
    out: Path
    version: Version = "v3.0"
    codec: str = "av1"
    # (shard camera, exported name) pairs; cameras not named keep their names.
    rename: tuple[tuple[str, str], ...] = ()
    # Export depth as lossless uint16 ``depth.<camera>`` features (where the shards have depth). Off by
    # default: LeRobot reads every column of the H rows of a delta_timestamps window, so a 640x480 depth
    # column makes each training sample ~H x 0.6 MB of Python lists (measured: 1.6 s per item at 160x120).
    depth: bool = False
    robot_type: str = ""

    @staticmethod
    def parse(
        shards: Path,
        out: Path,
        fmt: str = "lerobot",
        version: str = "v3.0",
        codec: str = "av1",
        rename: str | None = None,
        depth: bool = False,
    ) -> ExportOptions:
        if fmt != "lerobot":
            raise ExportError(f"--format {fmt}: unknown export format; the one format is 'lerobot'")
        if version not in VERSIONS:
            raise ExportError(f"--version {version}: expected v3.0 or v2.1")
        if codec not in ENCODERS:
            raise ExportError(f"--video-codec {codec}: expected one of {', '.join(ENCODERS)}")
        pairs: list[tuple[str, str]] = []
        for item in (rename or "").split(","):
            if not item.strip():
                continue
            src, sep, dst = item.partition("=")
            src, dst = src.strip(), dst.strip()
            if not sep or not src or not NAME_RE.match(dst):
                raise ExportError(
                    f"--rename {item!r}: expected CAMERA=NEW_NAME (letters, digits, _ . -), e.g. head=cam_high"
                )
            pairs.append((src, dst))
        return ExportOptions(Path(shards), Path(out), version, codec, tuple(pairs), depth)  # type: ignore[arg-type]


@dataclass(frozen=True)
class ExportReport:
    out: Path
    version: str
    codec: str
    fps: int
    episodes: int
    frames: int
    cameras: dict[str, str]  # exported name -> shard camera
    gaps_closed: int
    missing_frames: int
    images_filled: dict[str, int]
    commands_unknown: int
    data_bytes: int
    video_bytes: int
    seconds: float
    depth: list[str] = field(default_factory=list)
    carried: list[str] = field(default_factory=list)
    left_out: list[str] = field(default_factory=list)

    def render(self) -> str:
        cams = ", ".join(f"{k}<-{v}" if k != v else k for k, v in self.cameras.items())
        filled = ", ".join(f"{k}={v}" for k, v in self.images_filled.items() if v) or "none"
        return "\n".join(
            [
                f"export: LeRobot {self.version} dataset in {self.out} ({self.seconds:.1f} s)",
                f"  episodes {self.episodes}  frames {self.frames}  fps {self.fps}  cameras {cams} ({self.codec})",
                f"  gaps closed {self.gaps_closed} ({self.missing_frames} missing frames; timestamp = frame_index/fps, "
                f"true time in '{F.STAMP}')",
                f"  images repeated where the shards had none: {filled}",
                f"  frames whose command is unknown or invalid ('{F.COMMAND_VALID}' false; the state stands in): "
                f"{self.commands_unknown}",
                f"  depth (lossless uint16 mm): {', '.join(self.depth) or 'none'}",
                *(
                    [f"  kept from the source LeRobot dataset: {', '.join(self.carried)}"]
                    if self.carried
                    else []
                ),
                *(
                    [f"  source videos left out (not cameras of the pipeline): {', '.join(self.left_out)}"]
                    if self.left_out
                    else []
                ),
                f"  data {self.data_bytes / 1e6:.2f} MB  video {self.video_bytes / 1e6:.2f} MB",
            ]
        )


@dataclass
class _Episode:
    """One exported episode: its data table, lengths, counts and statistics."""

    table: Any
    length: int
    gaps: int
    missing: int
    filled: dict[str, int]
    stats: dict[str, dict[str, Any]]
    hists: dict[str, ImageHistogram]
    state: np.ndarray
    action: np.ndarray


class _Exporter:
    def __init__(self, opts: ExportOptions, shards: ShardFolder, root: Path) -> None:
        self.opts, self.shards, self.root = opts, shards, root
        info = shards.info
        self.fps = int(round(float(info["fps"])))
        if self.fps <= 0:
            raise ExportError(f"{shards.root}/meta/info.json: fps {info['fps']} is not positive")
        self.joints = list(info["robot"]["joints"])
        self.cams = camera_names(shards, opts.rename)
        self.cam_info = {name: info["cameras"][src] for name, src in self.cams.items()}
        for name, src in self.cams.items():
            if self.cam_info[name].get("rgb_encoding") not in ("jpeg", "png"):
                raise ExportError(f"{shards.root}: camera '{src}' has no JPEG/PNG images to encode as video")
        self.depth_cams = [n for n, c in self.cam_info.items() if opts.depth and c.get("depth")]
        self.slots = graph_slots(shards)
        self.unknown = 0
        self.carry = Carry.plan(shards.episodes, self.joints, list(self.cams))
        self.specs = {
            n: VideoSpec(opts.codec, self.fps, int(c["width"]), int(c["height"]))  # type: ignore[arg-type]
            for n, c in self.cam_info.items()
        }
        self.features = F.features(
            self.joints,
            self.cam_info,
            self.slots,
            {n: s.info() for n, s in self.specs.items()},
            opts.depth,
            self.carry.features,
        )
        self.tasks: list[str] = [str(t) for t in info.get("tasks", [])]

    # -- one episode -------------------------------------------------------------------------
    def episode(
        self, ep: dict[str, Any], new_index: int, row0: int, writers: dict[str, VideoWriter]
    ) -> _Episode:
        import pyarrow as pa

        t = self.shards.read_episode(ep)
        where = f"{self.shards.root / ep['shard']} episode {ep['episode_index']}"
        n = t.num_rows
        state = np.asarray(t[F.S_STATE].to_pylist(), dtype=np.float32).reshape(n, len(self.joints))
        chunks = np.asarray(t[F.S_ACTION].to_pylist(), dtype=np.float32).reshape(n, -1, len(self.joints))
        pads = np.asarray(t[F.S_ACTION_PAD].to_pylist(), dtype=bool).reshape(n, -1)
        frames = t[F.S_FRAME].to_numpy()
        stamps = t[F.S_STAMP].to_numpy()
        action, valid = F.per_frame_action(state, chunks, pads, frames)
        carried = self.carry.columns(ep, stamps, where)
        if self.carry.state_action:  # the source dataset's own values (the first frame's action included)
            state, action, valid = carried.pop(F.STATE), carried.pop(F.ACTION), carried.pop(F.COMMAND_VALID)
        pos, mask, nval, edges, emask, maps = F.graph_columns(
            t[F.S_NODE_TYPES].to_pylist(),
            t[F.S_NODE_LABELS].to_pylist(),
            t[F.S_NODE_POS].to_pylist(),
            t[F.S_NODE_VALID].to_pylist(),
            t[F.S_EDGES].to_pylist(),
            self.slots,
        )
        dets = [
            F.remap_detections(d or [], m) for d, m in zip(t[F.S_DETECTIONS].to_pylist(), maps, strict=True)
        ]
        cot_json = [str(x) for x in t[F.S_COT_JSON].to_pylist()]
        gaps, missing = F.count_gaps(stamps, frames, self.fps)
        task_index = t[F.S_TASK_INDEX].to_numpy().astype(np.int64)

        cols: dict[str, Any] = {
            F.STATE: nested(state),
            F.ACTION: nested(action),
            F.STAMP: pa.array(stamps.astype(np.int64)),
            F.SOURCE_FRAME: pa.array(frames.astype(np.int64)),
            F.COMMAND_VALID: pa.array(valid),
            F.NODE_POS: nested(pos),
            F.NODE_MASK: nested(mask),
            F.NODE_VALID: nested(nval),
            F.EDGES: nested(edges),
            F.EDGE_MASK: nested(emask),
            F.DETECTIONS: pa.array(dets, pa.string()),
            F.COT_TEXT: pa.array(t[F.S_COT_TEXT].to_pylist(), pa.string()),
            F.COT_JSON: pa.array(cot_json, pa.string()),
            F.FEASIBILITY: pa.array([F.feasibility_of(x) for x in cot_json], pa.string()),
        }
        cols.update(carried)
        self.unknown += int((~valid).sum())
        filled: dict[str, int] = {}
        hists: dict[str, ImageHistogram] = {}
        for name, src in self.cams.items():
            images = t[F.S_IMAGE + src].to_pylist()
            present = [b is not None for b in images]
            if not any(present):
                raise ExportError(
                    f"{where}: camera '{src}' has no image at all; leave the camera out of the "
                    "pipeline or re-record"
                )
            first = present.index(True)
            hist = ImageHistogram()
            last: np.ndarray | None = None
            for r in range(n):
                b = images[r] if present[r] else images[first] if last is None else None
                rgb = decode_image(b, f"{where} row {r} camera {src}") if b is not None else last
                assert rgb is not None
                writers[name].add(rgb)
                hist.add(rgb)
                last = rgb
            hists[name] = hist
            filled[name] = n - sum(present)
            if name in self.depth_cams:
                spec = self.cam_info[name]["depth"]
                depth = t[F.S_DEPTH + src].to_pylist()
                cols[F.DEPTH + name] = nested(
                    np.stack(
                        [depth_image(d, spec, f"{where} row {r} depth {src}") for r, d in enumerate(depth)]
                    )
                )
            ex = t[F.S_EXTRINSICS + src].to_pylist() if F.S_EXTRINSICS + src in t.column_names else [None] * n
            cols[F.EXTRINSICS + name] = nested(
                np.array([np.full(16, np.nan) if e is None else e for e in ex], dtype=np.float64).reshape(
                    n, 4, 4
                )
            )
            cols[F.IMAGE_MISSING + name] = pa.array([not p for p in present])
        k = np.arange(n, dtype=np.int64)
        cols[F.TIMESTAMP] = pa.array((k / self.fps).astype(np.float32))
        cols[F.FRAME_INDEX] = pa.array(k)
        cols[F.EPISODE_INDEX] = pa.array(np.full(n, new_index, dtype=np.int64))
        cols[F.INDEX] = pa.array(k + row0)
        cols[F.TASK_INDEX] = pa.array(task_index)
        names = [key for key, ft in self.features.items() if ft["dtype"] != "video"]
        table = pa.Table.from_arrays([cols[key] for key in names], names=names)
        stats = {F.STATE: vector_stats(state), F.ACTION: vector_stats(action)}
        for name, h in hists.items():
            stats[F.IMAGE + name] = h.stats()
        return _Episode(table, n, gaps, missing, filled, stats, hists, state, action)

    # -- the whole dataset ---------------------------------------------------------------------
    def info_json(self, episodes: int, frames: int, gaps: int, missing: int, videos: int) -> dict[str, Any]:
        info = self.shards.info
        v3 = self.opts.version == "v3.0"
        out: dict[str, Any] = {
            "codebase_version": self.opts.version,
            "robot_type": self.opts.robot_type or info["robot"].get("name") or None,
            "fps": self.fps,
            "features": self.features,
            "total_episodes": episodes,
            "total_frames": frames,
            "total_tasks": len(self.tasks),
            "chunks_size": CHUNKS_SIZE,
            "splits": {"train": f"0:{episodes}"},
            "data_path": V3_DATA if v3 else V21_DATA,
            "video_path": V3_VIDEO if v3 else V21_VIDEO,
        }
        if v3:
            out["data_files_size_in_mb"] = 100
            out["video_files_size_in_mb"] = 200
        else:
            out["total_chunks"] = (episodes - 1) // CHUNKS_SIZE + 1
            out["total_videos"] = videos
        out["graphcot"] = {
            "annotator_version": info.get("annotator_version"),
            "source": {
                "shards": str(self.shards.root.resolve()),
                "fps": info.get("fps"),
                "pipeline": info.get("pipeline", {}).get("name"),
                "pipeline_hash": info.get("pipeline", {}).get("hash"),
            },
            "clock": {
                "timestamp": "frame_index / fps on contiguous frames",
                "true_time": F.STAMP,
                "gaps_closed": gaps,
                "missing_frames": missing,
            },
            "action": {
                "definition": "the command at this frame; action[t+1 .. t+H] is the shards' action "
                "chunk of frame t (delta_timestamps {'action': [k / fps for k in 1..H]})",
                "horizon": info.get("action_horizon"),
                "first_frame": f"{F.COMMAND_VALID} false",
            },
            "graph": self.slots.info(),
            "cameras": {
                n: {
                    **{k: v for k, v in self.cam_info[n].items() if k != "columns"},
                    "source_camera": s,
                    "video": F.IMAGE + n,
                    "depth": F.DEPTH + n if n in self.depth_cams else None,
                    "extrinsics": F.EXTRINSICS + n,
                }
                for n, s in self.cams.items()
            },
            "robot": info.get("robot"),
            "tasks": self.tasks,
        }
        return out


def _merge_hists(eps: list[_Episode]) -> dict[str, ImageHistogram]:
    out: dict[str, ImageHistogram] = {}
    for e in eps:
        for k, h in e.hists.items():
            out.setdefault(k, ImageHistogram()).merge(h)
    return out


def _prepare_out(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise ExportError(f"{out}: exists and is a file; choose another --out")
    if out.is_dir() and any(out.iterdir()) and not (out / "meta" / "info.json").is_file():
        raise ExportError(
            f"{out}: exists, is not empty and is not a LeRobot dataset; choose another --out or remove it"
        )
    if (out / "meta" / "info.json").is_file():
        try:
            ok = "codebase_version" in json.loads((out / "meta" / "info.json").read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError):
            ok = False
        if not ok:
            raise ExportError(
                f"{out}: holds a meta/info.json that is not a LeRobot dataset's; choose another --out"
            )


def export_lerobot(opts: ExportOptions) -> ExportReport:
    """Write the LeRobot dataset; the report of what was written."""
    import pyarrow.parquet as pq

    t0 = time.monotonic()
    shards = ShardFolder.open(opts.shards)
    out = Path(opts.out)
    if out.resolve() == shards.root.resolve():
        raise ExportError(f"--out {out}: the shard folder itself; choose another folder")
    _prepare_out(out)
    v3 = opts.version == "v3.0"
    ex = _Exporter(opts, shards, out)
    done: list[_Episode] = []
    ep_rows: list[dict[str, Any]] = []
    with atomic_dir(out) as tmp:
        writers: dict[str, VideoWriter] = {}
        data_writer: Any = None
        if v3:
            writers = {
                n: VideoWriter(tmp / V3_VIDEO.format(video_key=F.IMAGE + n, chunk_index=0, file_index=0), s)
                for n, s in ex.specs.items()
            }
        row0 = 0
        try:
            for new_index, ep in enumerate(shards.episodes):
                chunk = new_index // CHUNKS_SIZE
                if not v3:
                    writers = {
                        n: VideoWriter(
                            tmp
                            / V21_VIDEO.format(
                                episode_chunk=chunk, video_key=F.IMAGE + n, episode_index=new_index
                            ),
                            s,
                        )
                        for n, s in ex.specs.items()
                    }
                start_frames = {n: w.frames for n, w in writers.items()}
                e = ex.episode(ep, new_index, row0, writers)
                if v3:
                    if data_writer is None:
                        path = tmp / V3_DATA.format(chunk_index=0, file_index=0)
                        path.parent.mkdir(parents=True, exist_ok=True)
                        data_writer = pq.ParquetWriter(path, e.table.schema, compression="zstd")
                    data_writer.write_table(e.table, row_group_size=1000)
                else:
                    for w in writers.values():
                        w.close()
                    path = tmp / V21_DATA.format(episode_chunk=chunk, episode_index=new_index)
                    path.parent.mkdir(parents=True, exist_ok=True)
                    pq.write_table(e.table, path, compression="zstd", row_group_size=1000)
                task = ex.tasks[int(ep.get("task_index", 0))] if ex.tasks else str(ep.get("task", ""))
                row: dict[str, Any] = {"episode_index": new_index, "tasks": [task], "length": e.length}
                if v3:
                    row.update(
                        {
                            "data/chunk_index": 0,
                            "data/file_index": 0,
                            "dataset_from_index": row0,
                            "dataset_to_index": row0 + e.length,
                        }
                    )
                    for n in writers:
                        key = F.IMAGE + n
                        row.update(
                            {
                                f"videos/{key}/chunk_index": 0,
                                f"videos/{key}/file_index": 0,
                                f"videos/{key}/from_timestamp": start_frames[n] / ex.fps,
                                f"videos/{key}/to_timestamp": (start_frames[n] + e.length) / ex.fps,
                            }
                        )
                    for feat, st in e.stats.items():
                        row.update(flat_columns(feat, st))
                    row.update({"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
                row.update(
                    {
                        "graphcot/episode": str(ep.get("episode", "")),
                        "graphcot/split": str(ep.get("split", "")),
                        "graphcot/gaps_closed": e.gaps,
                        "graphcot/missing_frames": e.missing,
                    }
                )
                ep_rows.append(row)
                done.append(e)
                row0 += e.length
        finally:
            if v3:
                for w in writers.values():
                    w.close()
                if data_writer is not None:
                    data_writer.close()
        frames = row0
        gaps = sum(e.gaps for e in done)
        missing = sum(e.missing for e in done)
        meta = tmp / "meta"
        meta.mkdir(exist_ok=True)
        all_stats: dict[str, Any] = {
            F.STATE: vector_stats(np.concatenate([e.state for e in done])),
            F.ACTION: vector_stats(np.concatenate([e.action for e in done])),
        }
        for n, h in _merge_hists(done).items():
            all_stats[F.IMAGE + n] = h.stats()
        (meta / "stats.json").write_bytes(dumps_json(all_stats))
        if v3:
            import pyarrow as pa

            path = meta / "episodes" / "chunk-000" / "file-000.parquet"
            path.parent.mkdir(parents=True)
            pq.write_table(pa.Table.from_pylist(ep_rows), path)
            write_tasks_parquet(meta / "tasks.parquet", ex.tasks)
        else:
            write_jsonl(meta / "episodes.jsonl", ep_rows)
            write_jsonl(meta / "tasks.jsonl", [{"task_index": i, "task": t} for i, t in enumerate(ex.tasks)])
            write_jsonl(
                meta / "episodes_stats.jsonl",
                [{"episode_index": i, "stats": e.stats} for i, e in enumerate(done)],
            )
        (meta / "info.json").write_bytes(
            dumps_json(ex.info_json(len(done), frames, gaps, missing, len(done) * len(ex.cams)))
        )
        data_bytes = sum(p.stat().st_size for p in (tmp / "data").rglob("*.parquet"))
        video_bytes = sum(p.stat().st_size for p in (tmp / "videos").rglob("*.mp4"))
    filled = {n: sum(e.filled[n] for e in done) for n in ex.cams}
    return ExportReport(
        out,
        opts.version,
        opts.codec,
        ex.fps,
        len(done),
        frames,
        dict(ex.cams),
        gaps,
        missing,
        filled,
        ex.unknown,
        data_bytes,
        video_bytes,
        time.monotonic() - t0,
        list(ex.depth_cams),
        [*ex.carry.features, *((F.STATE, F.ACTION) if ex.carry.state_action else ())],
        list(ex.carry.left_out),
    )
