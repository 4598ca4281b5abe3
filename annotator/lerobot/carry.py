"""A LeRobot dataset annotated by us and exported again keeps its own features.

Where the shards' episodes came from a LeRobot dataset (their ``source_log`` is one), the export copies
every non-video feature of that dataset that is not LeRobot's bookkeeping (``timestamp``, ``index``...)
and not one of ours (``features.is_ours``) row by row, matched by the frame's header stamp (the source
gives each frame ``stamp_ns`` when it has that feature, else its virtual log time). ``observation.state``
and ``action`` are the dataset's own values too (where their ``names`` are the pipeline's joints, in
order), so the first frame's action is known. Its video features are re-encoded from the shards' images
(as cameras of the pipeline); a video key the pipeline did not ingest is reported as left out.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from annotator.errors import ExportError
from annotator.lerobot import features as F


@dataclass(frozen=True)
class Carry:
    """What is copied from the source datasets (empty when the shards did not come from one)."""

    features: dict[str, dict[str, Any]]  # copied feature -> its declaration
    state_action: bool  # observation.state / action copied too
    left_out: tuple[str, ...]  # source video keys that are not cameras of the export

    @staticmethod
    def plan(episodes: list[dict[str, Any]], joints: list[str], cameras: list[str]) -> Carry:
        from annotator.sources.lerobot_source import LeRobotDataset, is_lerobot

        sources = sorted({str(ep.get("source_log", "")) for ep in episodes})
        if not sources or not all(s and Path(s).is_dir() and is_lerobot(Path(s)) for s in sources):
            return Carry({}, False, ())
        common: dict[str, dict[str, Any]] | None = None
        state_action = True
        videos: set[str] = set()
        for s in sources:
            ds = LeRobotDataset(Path(s))
            feats = {
                k: f
                for k, f in ds.features.items()
                if f.get("dtype") != "video"
                and k not in F.DEFAULT_KEYS
                and k not in (F.STATE, F.ACTION)
                and not F.is_ours(k)
            }
            common = feats if common is None else {k: f for k, f in common.items() if feats.get(k) == f}
            for key in (F.STATE, F.ACTION):
                state_action &= ds.features.get(key, {}).get("names") == joints
            videos |= set(ds.video_keys)
        exported = {F.IMAGE + c for c in cameras}
        return Carry(common or {}, state_action, tuple(sorted(videos - exported)))

    def columns(self, ep: dict[str, Any], stamps: np.ndarray, where: str) -> dict[str, Any]:
        """The copied columns of one shard episode (Arrow arrays in the shard rows' order)."""
        import pyarrow.parquet as pq

        from annotator.sources.lerobot_source import LeRobotDataset

        if not self.features and not self.state_action:
            return {}
        ds = LeRobotDataset(Path(ep["source_log"]))
        match = [e for e in ds.episodes if e.id == ep.get("episode")]
        if not match:
            raise ExportError(
                f"{where}: episode '{ep.get('episode')}' is not in its source {ds.root} any more; "
                "re-run the pipeline on the dataset"
            )
        src = match[0]
        keys = [*self.features, *((F.STATE, F.ACTION) if self.state_action else ())]
        path = ds.root / src.data_file
        own_valid = self.state_action and F.COMMAND_VALID in ds.features  # one of our exports, again
        cols = [
            *keys,
            "timestamp",
            "episode_index",
            "frame_index",
            *([F.STAMP] if F.STAMP in ds.features else []),
            *([F.COMMAND_VALID] if own_valid else []),
        ]
        t = pq.read_table(path, columns=cols, filters=[("episode_index", "=", src.index)]).sort_by(
            "frame_index"
        )
        if F.STAMP in t.column_names:
            own = t[F.STAMP].to_numpy().astype(np.int64)
        else:
            own = src.window[0] + np.rint(t["timestamp"].to_numpy().astype(np.float64) * 1e9).astype(np.int64)
        pos = {int(s): i for i, s in enumerate(own)}
        missing = [int(s) for s in stamps if int(s) not in pos]
        if missing:
            raise ExportError(
                f"{where}: frame stamp {missing[0]} is not a frame of {path} episode {src.index}; "
                "the dataset changed since it was annotated - re-run the pipeline"
            )
        take = t.take([pos[int(s)] for s in stamps])
        out = {k: take[k].combine_chunks() for k in self.features}
        if self.state_action:
            for k in (F.STATE, F.ACTION):
                arr = np.asarray(take[k].to_pylist(), dtype=np.float32).reshape(len(stamps), -1)
                out[k] = arr
            out[F.COMMAND_VALID] = (
                np.asarray(take[F.COMMAND_VALID].to_pylist(), dtype=bool).reshape(-1)
                if own_valid
                else np.ones(len(stamps), dtype=bool)
            )
        return out
