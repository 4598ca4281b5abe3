"""Streaming shard dataset: row groups in, normalised training samples out.

``ShardDataset`` is a ``torch.utils.data.IterableDataset`` that reads one Parquet row group at a
time (only the columns it uses; depth is never read), splits the row groups between DataLoader
workers by worker id, shuffles rows through a buffer, decodes only the JPEGs of the cameras it uses
(with libjpeg's DCT downscaling when the target is small), resizes them, normalises state and action
with ``meta/stats.json`` and tokenises the instruction and the CoT. ``collate`` pads variable-size
graphs and token sequences and builds masks and the graph adjacency. The same ``SampleTransform``
turns a shard row into model input at inference (``policy``).
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import torch
from torch.utils.data import IterableDataset, get_worker_info

from annotator.errors import SchemaError, WorkdirError
from annotator.shards import columns as C
from annotator.train.tokenizer import IGNORE, PAD, ByteTokenizer

NODE_TYPES = {"joint": 1, "end_effector": 2, "object": 3}  # 0 = padding, 4 = anything else
NUM_NODE_TYPES = 5
SPLITS = ("train", "validation", "all")


@dataclass(frozen=True)
class Normalizer:
    """z-score normalisation of state and action with the shard's stats (std floored at ``eps``)."""

    state_mean: np.ndarray
    state_std: np.ndarray
    action_mean: np.ndarray
    action_std: np.ndarray
    eps: float = 1e-3

    @classmethod
    def from_stats(cls, stats: dict[str, Any]) -> Normalizer:
        s, a = stats[C.OBSERVATION_STATE], stats[C.ACTION]
        return cls(
            np.asarray(s["mean"], np.float32),
            np.asarray(s["std"], np.float32),
            np.asarray(a["mean"], np.float32),
            np.asarray(a["std"], np.float32),
        )

    def to_dict(self) -> dict[str, list[float]]:
        return {
            "state_mean": self.state_mean.tolist(),
            "state_std": self.state_std.tolist(),
            "action_mean": self.action_mean.tolist(),
            "action_std": self.action_std.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict[str, list[float]]) -> Normalizer:
        a = {
            k: np.asarray(d[k], np.float32) for k in ("state_mean", "state_std", "action_mean", "action_std")
        }
        return cls(a["state_mean"], a["state_std"], a["action_mean"], a["action_std"])

    def state(self, x: np.ndarray) -> np.ndarray:
        return ((x - self.state_mean) / np.maximum(self.state_std, self.eps)).astype(np.float32)

    def action(self, x: np.ndarray) -> np.ndarray:
        return ((x - self.action_mean) / np.maximum(self.action_std, self.eps)).astype(np.float32)

    def unaction(self, x: np.ndarray) -> np.ndarray:
        return (x * np.maximum(self.action_std, self.eps) + self.action_mean).astype(np.float32)


@dataclass(frozen=True)
class SampleTransform:
    """Shard row (dict of numpy arrays / bytes) -> model sample (dict of tensors)."""

    cameras: tuple[str, ...]
    normalizer: Normalizer
    image_size: tuple[int, int] = (64, 48)  # (width, height)
    max_prompt_tokens: int = 48
    max_cot_tokens: int = 160
    # (width, height) of each camera's stored images (info.json), to choose libjpeg's downscaling.
    source_sizes: dict[str, tuple[int, int]] = field(default_factory=dict)
    tokenizer: ByteTokenizer = field(default_factory=ByteTokenizer)

    def image(self, data: bytes | None, source_size: tuple[int, int] = (0, 0)) -> tuple[np.ndarray, bool]:
        """Decode (downscaled inside libjpeg when the source is at least 2x the target), resize to
        ``image_size`` and return RGB float [3, h, w] in [0, 1] and whether there was an image."""
        w, h = self.image_size
        if data is None:
            return np.zeros((3, h, w), np.float32), False
        import cv2

        flag = cv2.IMREAD_COLOR
        sw, sh = source_size
        if data[:2] == b"\xff\xd8":
            for f, reduced in (
                (8, cv2.IMREAD_REDUCED_COLOR_8),
                (4, cv2.IMREAD_REDUCED_COLOR_4),
                (2, cv2.IMREAD_REDUCED_COLOR_2),
            ):
                if sw // f >= w and sh // f >= h:
                    flag = reduced
                    break
        img = cv2.imdecode(np.frombuffer(data, np.uint8), flag)
        if img is None:
            return np.zeros((3, h, w), np.float32), False
        if img.shape[:2] != (h, w):
            img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
        rgb = img[:, :, ::-1].transpose(2, 0, 1).astype(np.float32) / 255.0
        return np.ascontiguousarray(rgb), True

    def __call__(self, row: dict[str, Any]) -> dict[str, torch.Tensor]:
        imgs, ok = zip(
            *(self.image(row["images"].get(c), self.source_sizes.get(c, (0, 0))) for c in self.cameras),
            strict=True,
        )
        types = [NODE_TYPES.get(t, 4) for t in row["node_types"]]
        prompt = self.tokenizer.prompt(row["task"], self.max_prompt_tokens)
        cot_in, cot_tgt = self.tokenizer.cot(row.get("cot_text", ""), self.max_cot_tokens)
        sample = {
            "images": torch.from_numpy(np.stack(imgs)),
            "image_mask": torch.tensor(ok, dtype=torch.bool),
            "state": torch.tensor(self.normalizer.state(np.asarray(row["state"], np.float32))),
            "node_pos": torch.tensor(np.asarray(row["node_pos"], np.float32).reshape(-1, 3)),
            "node_type": torch.tensor(types, dtype=torch.long),
            "node_valid": torch.tensor(np.asarray(row["node_valid"], bool), dtype=torch.bool),
            "edges": torch.tensor(np.asarray(row["edges"], np.int64).reshape(-1, 2)),
            "prompt": torch.tensor(prompt, dtype=torch.long),
            "cot_in": torch.tensor(cot_in, dtype=torch.long),
            "cot_tgt": torch.tensor(cot_tgt, dtype=torch.long),
        }
        if "action" in row:
            sample["action"] = torch.tensor(self.normalizer.action(np.asarray(row["action"], np.float32)))
            sample["action_is_pad"] = torch.tensor(np.asarray(row["action_is_pad"], bool))
        return sample


def _pad1(seqs: list[torch.Tensor], value: int) -> torch.Tensor:
    n = max(1, max(len(s) for s in seqs))
    out = torch.full((len(seqs), n), value, dtype=seqs[0].dtype)
    for i, s in enumerate(seqs):
        out[i, : len(s)] = s
    return out


def collate(samples: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Stack fixed-size fields; pad graphs (node_mask, symmetric adjacency) and token sequences."""
    B = len(samples)
    n_max = max(1, max(len(s["node_type"]) for s in samples))
    node_pos = torch.zeros(B, n_max, 3)
    node_type = torch.zeros(B, n_max, dtype=torch.long)
    node_mask = torch.zeros(B, n_max, dtype=torch.bool)
    adj = torch.zeros(B, n_max, n_max)
    for i, s in enumerate(samples):
        n = len(s["node_type"])
        valid = s["node_valid"]
        node_pos[i, :n] = torch.where(valid[:, None], s["node_pos"], torch.zeros_like(s["node_pos"]))
        node_type[i, :n] = s["node_type"]
        node_mask[i, :n] = True
        e = s["edges"]
        if len(e):
            e = e[(e[:, 0] < n) & (e[:, 1] < n) & (e[:, 0] >= 0) & (e[:, 1] >= 0)]
            adj[i, e[:, 0], e[:, 1]] = 1.0
            adj[i, e[:, 1], e[:, 0]] = 1.0
    out = {
        "images": torch.stack([s["images"] for s in samples]),
        "image_mask": torch.stack([s["image_mask"] for s in samples]),
        "state": torch.stack([s["state"] for s in samples]),
        "node_pos": node_pos,
        "node_type": node_type,
        "node_mask": node_mask,
        "adj": adj,
        "prompt": _pad1([s["prompt"] for s in samples], PAD),
        "cot_in": _pad1([s["cot_in"] for s in samples], PAD),
        "cot_tgt": _pad1([s["cot_tgt"] for s in samples], IGNORE),
    }
    out["prompt_mask"] = out["prompt"] != PAD
    out["cot_mask"] = out["cot_in"] != PAD
    if "action" in samples[0]:
        out["action"] = torch.stack([s["action"] for s in samples])
        out["action_is_pad"] = torch.stack([s["action_is_pad"] for s in samples])
    return out


# ------------------------------------------------------------------------------------------ shards


@dataclass(frozen=True)
class ShardMeta:
    root: Path
    info: dict[str, Any]
    stats: dict[str, Any]
    split: dict[str, Any]
    episodes: list[dict[str, Any]]

    @classmethod
    def load(cls, root: Path) -> ShardMeta:
        root = Path(root)
        info_p, stats_p = root / "meta" / "info.json", root / "meta" / "stats.json"
        if not info_p.is_file():
            raise WorkdirError(
                f"{info_p}: missing; {root} is not a shard folder (make one with "
                f"'annotate shard --work W --out {root}')"
            )
        if not stats_p.is_file():
            raise WorkdirError(
                f"{stats_p}: missing, so state and action cannot be normalised; rerun "
                f"'annotate shard --work W --out {root}' to write it"
            )
        info = json.loads(info_p.read_text())
        stats = json.loads(stats_p.read_text())
        for key in (C.OBSERVATION_STATE, C.ACTION):
            if key not in stats or "mean" not in stats[key] or "std" not in stats[key]:
                raise WorkdirError(
                    f"{stats_p}: '{key}' mean/std missing; rerun 'annotate shard --work W --out {root}'"
                )
        split_p = root / "meta" / "split.json"
        split = json.loads(split_p.read_text()) if split_p.is_file() else {}
        eps_p = root / "meta" / "episodes.jsonl"
        episodes = [json.loads(x) for x in eps_p.read_text().splitlines()] if eps_p.is_file() else []
        return cls(root, info, stats, split, episodes)

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(self.info.get("cameras", {}))

    @property
    def source_sizes(self) -> dict[str, tuple[int, int]]:
        return {
            c: (int(v.get("width", 0)), int(v.get("height", 0)))
            for c, v in self.info.get("cameras", {}).items()
        }

    @property
    def joints(self) -> int:
        return int(self.info["features"][C.OBSERVATION_STATE]["shape"][0])

    @property
    def horizon(self) -> int:
        return int(self.info["action_horizon"])

    def episode_set(self, split: str) -> set[int]:
        if split not in SPLITS:
            raise SchemaError(f"split '{split}' is not one of {', '.join(SPLITS)}")
        if split == "all":
            return {int(e["episode_index"]) for e in self.episodes}
        chosen = set(self.split.get(split, []))
        if split == "train" and not chosen:  # a single-episode folder has no validation split
            chosen = {int(e["episode_index"]) for e in self.episodes}
        return chosen


def _offsets(col: pa.ChunkedArray) -> tuple[np.ndarray, pa.Array]:
    arr = col.combine_chunks()
    return np.asarray(arr.offsets.to_numpy(), dtype=np.int64) - int(arr.offsets[0].as_py()), pc.list_flatten(
        arr
    )


def rows_from_table(t: pa.Table, cameras: tuple[str, ...], joints: int, horizon: int) -> list[dict[str, Any]]:
    """Turn a row group into per-row dicts (vectorised over the row group, no per-value Python)."""
    n = t.num_rows
    out: list[dict[str, Any]] = []
    if n == 0:
        return out
    state = np.asarray(pc.list_flatten(t.column(C.OBSERVATION_STATE).combine_chunks()).to_numpy(), np.float32)
    state = state.reshape(n, joints)
    action = pad = None
    if C.ACTION in t.schema.names:
        a = pc.list_flatten(pc.list_flatten(t.column(C.ACTION).combine_chunks()))
        action = np.asarray(a.to_numpy(), np.float32).reshape(n, horizon, joints)
        pad = np.asarray(
            pc.list_flatten(t.column(C.ACTION_IS_PAD).combine_chunks()).to_numpy(zero_copy_only=False), bool
        ).reshape(n, horizon)
    pos_off, pos_flat = _offsets(t.column(C.GRAPH_NODE_POSITIONS))
    pos = np.asarray(pc.list_flatten(pos_flat).to_numpy(), np.float32).reshape(-1, 3)
    typ_off, typ_flat = _offsets(t.column(C.GRAPH_NODE_TYPES))
    types = typ_flat.to_pylist()
    val_off, val_flat = _offsets(t.column(C.GRAPH_NODE_VALID))
    valid = np.asarray(val_flat.to_numpy(zero_copy_only=False), bool)
    e_off, e_flat = _offsets(t.column(C.GRAPH_EDGE_INDEX))
    edges = np.asarray(pc.list_flatten(e_flat).to_numpy(), np.int64).reshape(-1, 2)
    task = t.column(C.TASK).to_pylist()
    cot = t.column(C.COT_TEXT).to_pylist() if C.COT_TEXT in t.schema.names else [""] * n
    imgs = {c: t.column(C.image_column(c)).to_pylist() for c in cameras}
    ep = t.column(C.EPISODE_INDEX).to_numpy()
    fr = t.column(C.FRAME_INDEX).to_numpy()
    for i in range(n):
        row: dict[str, Any] = {
            "episode_index": int(ep[i]),
            "frame_index": int(fr[i]),
            "state": state[i],
            "node_pos": pos[pos_off[i] : pos_off[i + 1]],
            "node_types": types[typ_off[i] : typ_off[i + 1]],
            "node_valid": valid[val_off[i] : val_off[i + 1]],
            "edges": edges[e_off[i] : e_off[i + 1]],
            "task": task[i],
            "cot_text": cot[i],
            "images": {c: imgs[c][i] for c in cameras},
        }
        if action is not None and pad is not None:
            row["action"], row["action_is_pad"] = action[i], pad[i]
        out.append(row)
    return out


@dataclass(frozen=True)
class DatasetOptions:
    # Which episodes: "train", "validation" (meta/split.json) or "all".
    split: str = "train"
    # Cameras fed to the model (default: every camera in info.json, in its order).
    cameras: tuple[str, ...] = ()
    # (width, height) of the resized images.
    image_size: tuple[int, int] = (64, 48)
    # Rows held in the shuffle buffer (0: no shuffling, shard order).
    shuffle_buffer: int = 256
    # Seed of the shuffling (per pass and worker).
    seed: int = 0
    # Repeat forever (re-shuffled each pass) or stop after one pass.
    loop: bool = True
    # Instruction tokens kept per sample.
    max_prompt_tokens: int = 48
    # CoT tokens kept per sample (longer texts are cut).
    max_cot_tokens: int = 160


class ShardDataset(IterableDataset[dict[str, torch.Tensor]]):
    """Streams samples from a shard folder (see the module docstring)."""

    def __init__(self, root: Path, options: DatasetOptions = DatasetOptions()) -> None:
        self.meta = ShardMeta.load(root)
        self.options = options
        self.cameras = options.cameras or self.meta.cameras
        unknown = [c for c in self.cameras if c not in self.meta.cameras]
        if unknown:
            raise SchemaError(
                f"{root}/meta/info.json: camera '{unknown[0]}' is not in the shards "
                f"({', '.join(self.meta.cameras)})"
            )
        self.transform = SampleTransform(
            self.cameras,
            Normalizer.from_stats(self.meta.stats),
            options.image_size,
            options.max_prompt_tokens,
            options.max_cot_tokens,
            self.meta.source_sizes,
        )
        self.episodes = self.meta.episode_set(options.split)
        self.units = self._units()
        if not self.units:
            raise WorkdirError(
                f"{root}: no rows in the '{options.split}' split; use another split or more episodes"
            )
        self.columns = [
            C.EPISODE_INDEX,
            C.FRAME_INDEX,
            C.TASK,
            C.COT_TEXT,
            C.OBSERVATION_STATE,
            C.ACTION,
            C.ACTION_IS_PAD,
            C.GRAPH_NODE_POSITIONS,
            C.GRAPH_NODE_TYPES,
            C.GRAPH_NODE_VALID,
            C.GRAPH_EDGE_INDEX,
            *(C.image_column(c) for c in self.cameras),
        ]

    def _units(self) -> list[tuple[str, int]]:
        """(file, row group) pairs holding rows of the chosen episodes (from the row-group statistics)."""
        units = []
        for rel in self.meta.info.get("files", []):
            md = pq.read_metadata(self.meta.root / rel)
            col = md.schema.names.index(C.EPISODE_INDEX) if C.EPISODE_INDEX in md.schema.names else None
            for g in range(md.num_row_groups):
                st = md.row_group(g).column(col).statistics if col is not None else None
                if st is not None and st.has_min_max:
                    if not any(int(st.min) <= e <= int(st.max) for e in self.episodes):
                        continue
                units.append((rel, g))
        return units

    def worker_units(self) -> list[tuple[str, int]]:
        wi = get_worker_info()
        return self.units if wi is None else self.units[wi.id :: wi.num_workers]

    def read_unit(self, rel: str, group: int) -> list[dict[str, Any]]:
        t = pq.ParquetFile(self.meta.root / rel).read_row_group(group, columns=self.columns)
        keep = np.isin(t.column(C.EPISODE_INDEX).to_numpy(), np.fromiter(self.episodes, np.int64))
        if not keep.all():
            t = t.filter(pa.array(keep))
        return rows_from_table(t, self.cameras, self.meta.joints, self.meta.horizon)

    def raw_rows(self) -> Iterator[dict[str, Any]]:
        """Undecoded rows, shuffled through the buffer (the dataset's order without the transform)."""
        wi = get_worker_info()
        wid = 0 if wi is None else wi.id
        units = self.worker_units()
        if not units:
            return
        epoch = 0
        opts = self.options
        while True:
            rng = np.random.default_rng([opts.seed, epoch, wid])
            order = rng.permutation(len(units)) if opts.shuffle_buffer > 0 else np.arange(len(units))
            buf: list[dict[str, Any]] = []
            for u in order:
                for row in self.read_unit(*units[int(u)]):
                    if opts.shuffle_buffer <= 0:
                        yield row
                        continue
                    buf.append(row)
                    if len(buf) >= opts.shuffle_buffer:
                        j = int(rng.integers(len(buf)))
                        buf[j], buf[-1] = buf[-1], buf[j]
                        yield buf.pop()
            for j in rng.permutation(len(buf)):
                yield buf[int(j)]
            epoch += 1
            if not opts.loop:
                return

    def __iter__(self) -> Iterator[dict[str, torch.Tensor]]:
        for row in self.raw_rows():
            yield self.transform(row)
