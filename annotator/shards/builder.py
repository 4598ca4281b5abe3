"""The entry points of the shard build: ``ShardBuilder`` (one episode at a time) and ``build_shards``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from annotator import artifacts
from annotator.config import PipelineConfig
from annotator.errors import WorkdirError
from annotator.shards.columns import CameraPlan, shard_schema, writer_options
from annotator.shards.meta import write_meta
from annotator.shards.plan import EpisodeRecord, plan_cameras
from annotator.shards.rows import episode_tables, instruction
from annotator.workdir import STAGES, Workdir, atomic_dir, read_json


def check_out_folder(out: Path) -> None:
    """A shard folder may replace nothing but an empty folder or an older shard folder (never a user's files)."""
    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not (out / "meta" / "info.json").is_file())):
        raise WorkdirError(f"{out}: exists and is not a shard folder; choose another --out or remove it")


class ShardBuilder:
    """Writes a shard folder one episode at a time, in the order the episodes are added.

    ``annotate run`` adds each episode as soon as it and every episode before it are complete, so the
    shards are written while later episodes are still being processed; ``build_shards`` adds a list.
    The result depends only on the episodes added and their order: episode_index counts the added
    episodes, task_index is the task's place in ``info.tasks`` (tasks in order of first appearance),
    and a new shard file starts after the episode that brings the current one past the target size.
    Use as a context manager: ``finish()`` renames the folder into place; leaving the block without it
    (an error, ``abort()``) removes everything written.
    """

    def __init__(self, work: Workdir, cfg: PipelineConfig, out: Path) -> None:
        self.work, self.cfg, self.out = work, cfg, Path(out)
        check_out_folder(self.out)
        self.pipeline_hash = cfg.hash()
        self.cameras: list[CameraPlan] | None = None
        self.schema: pa.Schema | None = None
        self.records: list[EpisodeRecord] = []
        self.tasks: list[str] = []
        self.shard_files: list[str] = []
        self.rows = 0
        self._wopts: dict[str, Any] = {}
        self._writer: pq.ParquetWriter | None = None
        self._current = ""
        self._cm: Any = None
        self.tmp = Path()
        self.finished = False

    def __enter__(self) -> ShardBuilder:
        self._cm = atomic_dir(self.out)
        self.tmp = self._cm.__enter__()
        (self.tmp / "data").mkdir()
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if self.finished:
            return
        self._close_writer()
        if exc_type is None:  # left without finish(): nothing is kept
            self._cm.__exit__(WorkdirError, WorkdirError(f"{self.out}: shard build abandoned"), None)
        else:
            self._cm.__exit__(exc_type, exc, tb)

    def abort(self) -> None:
        """Remove everything written so far; the old shard folder (if any) stays as it was."""
        if not self.finished and self._cm is not None:
            self.__exit__(None, None, None)
            self.finished = True

    def _close_writer(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def add(self, episode: str) -> None:
        """Append one complete episode (ingest, align, graph and cot done) to the shards."""
        work, cfg = self.work, self.cfg
        for stage in STAGES:
            work.require(episode, stage)
        if self.cameras is None:
            self.cameras = plan_cameras(work, cfg, [episode])
            self.schema = shard_schema(cfg, self.cameras, self.pipeline_hash)
            self._wopts = writer_options(self.schema, cfg)
        else:  # the same encodings and sizes as the first episode, or a clear error
            plan_cameras(work, cfg, [self.records[0].episode, episode])
        assert self.schema is not None
        md = read_json(work.stage_dir(episode, "ingest") / artifacts.METADATA_FILE)
        sim = md.get("sim") or {}
        rec = EpisodeRecord(
            episode=episode,
            index=len(self.records),
            source_log=str(md.get("source_log", "")),
            task=instruction(cfg, md),
            task_name=str(sim.get("task", cfg.name)),
            variant=sim.get("variant"),
        )
        if rec.task not in self.tasks:
            self.tasks.append(rec.task)
        if self._writer is None:
            self._current = f"data/shard-{len(self.shard_files):05d}.parquet"
            self.shard_files.append(self._current)
            self._writer = pq.ParquetWriter(self.tmp / self._current, self.schema, **self._wopts)
        rec.row_start, rec.shard = self.rows, self._current
        for t in episode_tables(work, cfg, self.cameras, rec, self.tasks.index(rec.task), self.schema):
            self._writer.write_table(t, row_group_size=max(1, cfg.shard.row_group_rows))
        self.rows += rec.length
        self.records.append(rec)
        if (self.tmp / self._current).stat().st_size >= cfg.shard.target_shard_mb * 1024 * 1024:
            self._close_writer()

    def finish(self) -> dict[str, Any]:
        """Write meta/ and rename the folder into place; the summary of what was written."""
        if not self.records:
            raise WorkdirError(f"{self.work.root}: no episodes to shard")
        assert self.cameras is not None
        self._close_writer()
        write_meta(self.tmp, self.work, self.cfg, self.cameras, self.records, self.tasks, self.shard_files,
                    self.pipeline_hash)
        self._cm.__exit__(None, None, None)
        self.finished = True
        size = sum((self.out / f).stat().st_size for f in self.shard_files)
        return {
            "episodes": len(self.records),
            "frames": self.rows,
            "shards": len(self.shard_files),
            "mb": round(size / 1e6, 3),
            "out": str(self.out),
        }


def build_shards(work: Workdir, cfg: PipelineConfig, episodes: list[str], out: Path) -> dict[str, Any]:
    """Write the shard folder ``out`` from the completed episodes, in sorted order (module docstring)."""
    episodes = sorted(episodes)
    if not episodes:
        raise WorkdirError(f"{work.root}: no episodes to shard")
    with ShardBuilder(work, cfg, out) as builder:  # each add checks its episode; an error keeps nothing
        for ep in episodes:
            builder.add(ep)
        return builder.finish()
