"""``annotate train``: co-training with CoT supervision dropout on shards; checkpoint + JSON loss log.

``DIR/checkpoint.pt`` holds the model weights, its config, the normalisation stats, the cameras and
the dataset options, so ``policy.GraphCoTPolicy.load`` needs nothing else. ``DIR/train_log.json``
holds the options and, per step, the total, action and CoT losses and the fraction of samples whose
CoT loss was applied (1 - mean d). Both are written atomically at the end.
"""

from __future__ import annotations

import dataclasses
import io
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from annotator.errors import ConfigError

CHECKPOINT = "checkpoint.pt"
LOG = "train_log.json"
CHECKPOINT_FORMAT = "graphcot-annotator.train/1"
ABLATIONS = ("", "graph", "cot")


@dataclass(frozen=True)
class TrainOptions:
    # The shard folder to train on (the --out of `annotate shard`).
    shards: Path
    # Where the checkpoint and the training log are written.
    out: Path
    # Optimiser steps.
    steps: int = 300
    # Samples per step.
    batch_size: int = 16
    # CoT supervision dropout probability p (d ~ Bernoulli(p) per sample).
    cot_dropout: float = 0.5
    # DataLoader worker processes (row groups are split between them).
    workers: int = 0
    # Seed of the initial weights, the shuffling, the CoT dropout and the flow-matching noise.
    seed: int = 0
    # AdamW learning rate.
    lr: float = 1e-3
    # Weight of the CoT (next-token) loss.
    lambda_cot: float = 1.0
    # Weight of the action (flow-matching) loss.
    lambda_action: float = 1.0
    # tau ~ Beta(alpha, beta); tau = 0 is pure noise, tau = 1 the action (the paper's convention).
    beta_alpha: float = 1.0
    # The Beta distribution's beta (see beta_alpha).
    beta_beta: float = 1.5
    # Model width.
    d_model: int = 64
    # Input image size (width, height) the shard images are resized to.
    image_size: tuple[int, int] = (64, 48)
    # The image stem's stride in pixels (tokens = w/patch x h/patch).
    patch: int = 16
    # CoT tokens kept per sample (longer texts are cut).
    max_cot_tokens: int = 160
    # Rows held in the dataset's shuffle buffer.
    shuffle_buffer: int = 256
    # Which episodes: "train", "validation" (meta/split.json) or "all".
    split: str = "train"
    # torch intra-op threads while training (restored afterwards): this model is so small that one
    # thread is fastest, and on a loaded machine more threads make each step several times slower.
    threads: int = 1
    # Ablation of the paper's Table 2: "" (the full model), "graph" (no graph tokens) or "cot" (no CoT).
    ablate: str = ""

    def check(self) -> None:
        if self.ablate not in ABLATIONS:
            raise ConfigError(f"train --ablate: '{self.ablate}' is not one of {', '.join(a for a in ABLATIONS if a)}")
        if self.steps < 1:
            raise ConfigError(f"train --steps: must be at least 1, got {self.steps}")
        if self.batch_size < 1:
            raise ConfigError(f"train --batch-size: must be at least 1, got {self.batch_size}")
        if not 0.0 <= self.cot_dropout <= 1.0:
            raise ConfigError(f"train --cot-dropout: must be in [0, 1], got {self.cot_dropout}")
        if self.workers < 0:
            raise ConfigError(f"train --workers: must be >= 0, got {self.workers}")


@dataclass(frozen=True)
class TrainResult:
    out: Path
    steps: int
    first: dict[str, float | None]
    last: dict[str, float | None]
    checkpoint: Path
    log: Path

    def render(self) -> str:
        def fmt(d: dict[str, float | None]) -> str:
            return " ".join(f"{k}={'-' if v is None else f'{v:.4f}'}" for k, v in d.items())

        return (
            f"train: {self.steps} steps; first {fmt(self.first)}; last(mean of 10) {fmt(self.last)}\n"
            f"  checkpoint {self.checkpoint}\n  log {self.log}"
        )


def _mean(rows: list[dict[str, Any]], key: str) -> float | None:
    vals = [r[key] for r in rows if r.get(key) is not None]
    return float(sum(vals) / len(vals)) if vals else None


def train_model(opts: TrainOptions) -> TrainResult:
    """Train for ``opts.steps`` steps and write the checkpoint and the loss log into ``opts.out``."""
    opts.check()
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(max(1, opts.threads))
    try:
        return _train(opts)
    finally:
        torch.set_num_threads(previous)


def _train(opts: TrainOptions) -> TrainResult:
    import torch
    from torch.utils.data import DataLoader
    from tqdm import tqdm

    from annotator.train.dataset import DatasetOptions, ShardDataset, collate
    from annotator.train.model import GraphCoTModel, ModelConfig
    from annotator.workdir import atomic_write_bytes, atomic_write_json

    torch.manual_seed(opts.seed)
    ds_opts = DatasetOptions(
        split=opts.split,
        image_size=opts.image_size,
        shuffle_buffer=opts.shuffle_buffer,
        seed=opts.seed,
        max_cot_tokens=opts.max_cot_tokens,
    )
    ds = ShardDataset(opts.shards, ds_opts)
    loader = DataLoader(
        ds,
        batch_size=opts.batch_size,
        collate_fn=collate,
        num_workers=opts.workers,
        persistent_workers=opts.workers > 0,
    )
    mcfg = ModelConfig(
        joints=ds.meta.joints,
        horizon=ds.meta.horizon,
        cameras=len(ds.cameras),
        image_size=opts.image_size,
        d_model=opts.d_model,
        patch=opts.patch,
        max_text_tokens=ds_opts.max_prompt_tokens + opts.max_cot_tokens,
        use_graph=opts.ablate != "graph",
        use_cot=opts.ablate != "cot",
    )
    model = GraphCoTModel(mcfg)
    optim = torch.optim.AdamW(model.parameters(), lr=opts.lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.LambdaLR(optim, lambda s: min(1.0, (s + 1) / 20))
    gen = torch.Generator().manual_seed(opts.seed + 1)
    beta = torch.distributions.Beta(torch.tensor(opts.beta_alpha), torch.tensor(opts.beta_beta))

    log: list[dict[str, Any]] = []
    it = iter(loader)
    bar = tqdm(
        range(opts.steps),
        desc="train",
        unit="step",
        file=sys.stderr,
        disable=not sys.stderr.isatty(),
        dynamic_ncols=True,
    )
    model.train()
    for step in bar:
        batch = next(it)
        B = batch["state"].shape[0]
        drop = torch.rand(B, generator=gen) < opts.cot_dropout
        tau = beta.sample((B,))
        noise = torch.randn(batch["action"].shape, generator=gen)
        out = model.losses(batch, drop, tau, noise, opts.lambda_cot, opts.lambda_action)
        optim.zero_grad(set_to_none=True)
        out["loss"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optim.step()
        sched.step()
        applied = float(out["cot_applied"])
        rec = {
            "step": step,
            "loss": float(out["loss"].detach()),
            "action_loss": float(out["action"].detach()),
            "cot_loss": float(out["cot"].detach()) if applied > 0 else None,
            "cot_applied": applied,
        }
        log.append(rec)
        bar.set_postfix(
            loss=f"{rec['loss']:.3f}",
            action=f"{rec['action_loss']:.3f}",
            cot="-" if rec["cot_loss"] is None else f"{rec['cot_loss']:.3f}",
        )

    opts.out.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    torch.save(
        {
            "format": CHECKPOINT_FORMAT,
            "model_config": mcfg.to_dict(),
            "state_dict": model.state_dict(),
            "normalizer": ds.transform.normalizer.to_dict(),
            "cameras": list(ds.cameras),
            "source_sizes": {c: list(v) for c, v in ds.meta.source_sizes.items()},
            "dataset": {
                "image_size": list(opts.image_size),
                "max_prompt_tokens": ds_opts.max_prompt_tokens,
                "max_cot_tokens": opts.max_cot_tokens,
            },
            "joints": ds.meta.info["features"]["observation.state"]["names"],
            "steps": opts.steps,
        },
        buf,
    )
    ckpt = opts.out / CHECKPOINT
    atomic_write_bytes(ckpt, buf.getvalue())
    options = {k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(opts).items()}
    options["image_size"] = list(opts.image_size)
    log_path = opts.out / LOG
    atomic_write_json(log_path, {"options": options, "steps": log, "shards": str(opts.shards)})
    keys = ("loss", "action_loss", "cot_loss")
    first = {k: log[0][k] for k in keys}
    last = {k: _mean(log[-10:], k) for k in keys}
    return TrainResult(opts.out, opts.steps, first, last, ckpt, log_path)
