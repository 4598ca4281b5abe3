"""Open-loop metrics of a checkpoint on a shard split (``annotate train`` prints them at the end;
``annotate eval --open-loop`` on demand).

- **Action MSE**: the flow's chunk (Euler-integrated from seeded noise) against the recorded chunk,
  in normalised action units over the non-padding steps, without the CoT (the hybrid mode between CoT
  frames) and with the ground-truth CoT as input; beside it the **hold baseline**: the chunk that
  repeats the current state. ``ratio`` = action MSE / hold MSE (below 1: better than standing still).
- **CoT next-token accuracy**: teacher-forced greedy next byte over the CoT's target tokens.
- **Future-state error**: the ground-truth CoT is fed up to its ``FUTURE STATE:`` tag, the model
  greedily decodes the rest of the line, and its numbers are read back (``cot.render``) and compared
  with the recorded ones: mean absolute joint error (rad, both arms' 7 joints) and end-effector
  distance (m). Rows whose tag lies beyond the model's CoT length cannot be decoded and are counted.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np


@dataclass(frozen=True)
class OpenLoopOptions:
    # The shard folder and the checkpoint (DIR/checkpoint.pt of `annotate train`).
    shards: Path
    checkpoint: Path
    # Which episodes: "validation" (meta/split.json), "train" or "all".
    split: str = "validation"
    # Rows evaluated, evenly spaced over the split (0: all).
    max_rows: int = 256
    # Rows whose FUTURE STATE is decoded (greedy generation is the slow part).
    future_rows: int = 8
    seed: int = 0
    batch_size: int = 32
    flow_steps: int = 10


def _even(n: int, k: int) -> list[int]:
    if k <= 0 or k >= n:
        return list(range(n))
    return sorted({int(round(x)) for x in np.linspace(0, n - 1, k)})


def open_loop_metrics(opts: OpenLoopOptions) -> dict[str, Any]:
    """The metrics (see the module docstring) as a JSON-able dict (torch on one thread, as in training)."""
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _metrics(opts)
    finally:
        torch.set_num_threads(previous)


def _metrics(opts: OpenLoopOptions) -> dict[str, Any]:
    import torch

    from annotator.train.dataset import DatasetOptions, ShardDataset, collate
    from annotator.train.policy import GraphCoTPolicy
    from annotator.train.tokenizer import IGNORE

    policy = GraphCoTPolicy.load(opts.checkpoint, flow_steps=opts.flow_steps, seed=opts.seed)
    model, tf = policy.model, policy.transform
    ds = ShardDataset(opts.shards, DatasetOptions(split=opts.split, cameras=tf.cameras, image_size=tf.image_size,
                                                  shuffle_buffer=0, loop=False, max_cot_tokens=tf.max_cot_tokens,
                                                  max_prompt_tokens=tf.max_prompt_tokens))
    rows = list(ds.raw_rows())
    rows = [rows[i] for i in _even(len(rows), opts.max_rows)]
    gen = torch.Generator().manual_seed(opts.seed)
    norm = tf.normalizer
    sums = {"mse": 0.0, "mse_cot": 0.0, "hold": 0.0, "n": 0.0, "tok_ok": 0.0, "tok_n": 0.0}
    use_cot = model.cfg.use_cot
    with torch.no_grad():
        for lo in range(0, len(rows), opts.batch_size):
            chunk = rows[lo:lo + opts.batch_size]
            batch = collate([tf(r) for r in chunk])
            A = batch["action"]
            keep = (~batch["action_is_pad"]).to(A.dtype)[..., None].expand_as(A)
            hold = torch.tensor(np.stack([norm.action(np.broadcast_to(np.asarray(r["state"], np.float32), A.shape[1:]))
                                          for r in chunk]))
            sums["hold"] += float((((hold - A) ** 2) * keep).sum())
            sums["n"] += float(keep.sum())
            noise = torch.randn(A.shape, generator=gen)
            pred = _predict(model, batch, None, noise, opts.flow_steps)
            sums["mse"] += float((((pred - A) ** 2) * keep).sum())
            if use_cot:
                pred_c = _predict(model, batch, batch["cot_in"], noise, opts.flow_steps)
                sums["mse_cot"] += float((((pred_c - A) ** 2) * keep).sum())
                logits = model.cot_logits(model.encode(batch, batch["cot_in"]))
                tgt = batch["cot_tgt"]
                mask = tgt != IGNORE
                sums["tok_ok"] += float(((logits.argmax(-1) == tgt) & mask).sum())
                sums["tok_n"] += float(mask.sum())
    n = max(sums["n"], 1.0)
    mse, hold_mse = sums["mse"] / n, sums["hold"] / n
    out: dict[str, Any] = {
        "split": opts.split,
        "rows": len(rows),
        "action_mse": mse,
        "action_mse_with_cot": sums["mse_cot"] / n if use_cot else None,
        "hold_mse": hold_mse,
        "ratio_to_hold": mse / hold_mse if hold_mse > 0 else float("nan"),
        "cot_token_accuracy": sums["tok_ok"] / sums["tok_n"] if use_cot and sums["tok_n"] else None,
        "use_graph": model.cfg.use_graph,
        "use_cot": use_cot,
    }
    out.update(_future_state(policy, rows, opts.future_rows) if use_cot else
               {"future_joint_mae_rad": None, "future_ee_error_m": None, "future_generated": 0, "future_parsed": 0})
    return out


def _predict(model: Any, batch: dict[str, Any], cot_in: Any, noise: Any, steps: int) -> Any:
    """The flow's chunk (normalised) without the CoT (``cot_in`` None) or conditioned on ``cot_in``."""
    import torch

    from annotator.train.model import integrate_flow

    prefix = model.encode(batch, cot_in)
    use = torch.full((noise.shape[0],), cot_in is not None, dtype=torch.bool)

    def field(x: Any, tau: Any) -> Any:
        return model.velocity(x, tau, batch["state"], prefix, use)

    return integrate_flow(field, noise, steps)


def _future_state(policy: Any, rows: list[dict[str, Any]], k: int) -> dict[str, Any]:
    """Decode the FUTURE STATE line of ``k`` evenly spaced rows (see the module docstring)."""
    import torch

    from annotator.cot.render import parse_future_state
    from annotator.train.dataset import collate
    from annotator.train.tokenizer import EOS, SEP

    tag = b"FUTURE STATE:"
    joint_err: list[float] = []
    ee_err: list[float] = []
    tried = parsed = 0
    limit = policy.max_cot_tokens
    for i in _even(len(rows), k) if k > 0 else []:
        row = rows[i]
        text = str(row.get("cot_text") or "")
        body = text.encode("utf-8")
        at = body.find(tag)
        tried += 1
        if at < 0 or at + len(tag) + 1 >= limit - 1:
            continue  # not in the text, or beyond what the model was trained to generate
        truth = parse_future_state(text)
        batch = collate([policy.transform({**row, "cot_text": ""})])
        tokens = [SEP, *body[: at + len(tag) + 1]]
        with torch.no_grad():
            while len(tokens) < limit:
                prefix = policy.model.encode(batch, torch.tensor([tokens]))
                nxt = int(policy.model.cot_logits(prefix)[0, -1].argmax())
                if nxt == EOS or nxt == ord("\n"):
                    break
                tokens.append(nxt)
        guess = parse_future_state(policy.tokenizer.decode(tokens[1:]))
        errs = [(guess[a], truth[a]) for a in truth if a in guess and len(guess[a]["joints"]) == len(truth[a]["joints"])]
        if not errs:
            continue
        parsed += 1
        joint_err += [float(np.mean(np.abs(np.subtract(g["joints"], t["joints"])))) for g, t in errs]
        ee_err += [float(np.linalg.norm(np.subtract(g["end_effector"], t["end_effector"]))) for g, t in errs]
    return {
        "future_joint_mae_rad": float(np.mean(joint_err)) if joint_err else None,
        "future_ee_error_m": float(np.mean(ee_err)) if ee_err else None,
        "future_generated": tried,
        "future_parsed": parsed,
    }
