"""Does the data train a better policy? Simulate, annotate, train, and evaluate closed loop (issue 18).

1. Simulate K episodes per variant of one task (`annotate sim`, seed 0) and run the pipeline on them
   (`annotate run`: ingest, align, graph, cot, shard).
2. Train the full model, `--ablate graph` and `--ablate cot` for M steps each (same split, seed, steps)
   and print the open-loop table on the validation split.
3. Run the trained full model closed loop beside the `scripted` and `hold` references: N trials per
   variant on unseen scenes (eval seed 1000), and print the closed-loop table.

The defaults are sized to finish in under 30 minutes on the 2-core development machine; every phase's
wall time is printed (the budget the numbers came from).

    .venv/bin/python benchmarks/bench_eval.py [--task food_preparation] [--episodes 3] [--steps 200]
        [--trials 4] [--time-limit 8] [--execute 3] [--resolution 160x120] [--keep DIR]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="food_preparation")
    ap.add_argument("--episodes", type=int, default=3, help="simulated episodes per variant (training data)")
    ap.add_argument("--seconds", type=float, default=6.0, help="simulated seconds per episode")
    ap.add_argument("--resolution", default="160x120")
    ap.add_argument("--steps", type=int, default=200, help="training steps per model")
    ap.add_argument("--max-cot-tokens", type=int, default=160, help="CoT bytes learnt (train --max-cot-tokens)")
    ap.add_argument("--trials", type=int, default=4, help="closed-loop trials per variant and policy")
    ap.add_argument("--time-limit", type=float, default=8.0, help="simulated seconds per trial")
    ap.add_argument("--execute", type=int, default=3,
                    help="actions of each chunk executed per policy call (3: the policy runs at 10 Hz)")
    ap.add_argument("--eval-seed", type=int, default=1000, help="seed of the evaluation scenes (unseen)")
    ap.add_argument("--workers", type=int, default=2, help="annotate run workers")
    ap.add_argument("--keep", type=Path, default=None, help="keep the logs, work folder, shards and runs here")
    args = ap.parse_args()

    from annotator.driver import RunOptions, run_pipeline
    from annotator.eval.closed_loop import EvalOptions, run_eval
    from annotator.eval.metrics import OpenLoopOptions, open_loop_metrics
    from annotator.eval.report import render_open_loop, render_table
    from annotator.train.loop import TrainOptions, train_model

    root = args.keep or Path(tempfile.mkdtemp(prefix="bench_eval_"))
    root.mkdir(parents=True, exist_ok=True)
    cfg = _common.load(args.task)
    phases: dict[str, float] = {}
    t_all = time.perf_counter()

    t0 = time.perf_counter()
    logs: list[Path] = []
    for v in (1, 2, 3):
        logs += _common.simulate(root / "logs", task=args.task, seconds=args.seconds, resolution=args.resolution,
                                 episodes=args.episodes, seed=0, variant=v)
    phases["simulate"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    shards = root / "shards"
    with contextlib.redirect_stdout(io.StringIO()):
        res = run_pipeline(RunOptions(logs=tuple(logs), work=root / "work", out=shards, workers=args.workers), cfg)
    if not res.ok:
        print(res.render())
        raise SystemExit(2)
    phases["annotate run"] = time.perf_counter() - t0

    open_loop: dict[str, dict[str, object]] = {}
    checkpoints: dict[str, Path] = {}
    for name, ablate in (("full", ""), ("--ablate graph", "graph"), ("--ablate cot", "cot")):
        t0 = time.perf_counter()
        tr = train_model(TrainOptions(shards=shards, out=root / "runs" / (ablate or "full"), steps=args.steps,
                                      seed=0, ablate=ablate, max_cot_tokens=args.max_cot_tokens))
        phases[f"train {name}"] = time.perf_counter() - t0
        checkpoints[name] = tr.checkpoint
        t0 = time.perf_counter()
        open_loop[name] = open_loop_metrics(OpenLoopOptions(shards=shards, checkpoint=tr.checkpoint))
        phases[f"open loop {name}"] = time.perf_counter() - t0

    tables = []
    for policy in ("checkpoint", "scripted", "hold"):
        t0 = time.perf_counter()
        opts = EvalOptions.parse(task=args.task, variants=(1, 2, 3), trials=args.trials, seed=args.eval_seed,
                                 out=root / "eval" / policy, policy=policy,
                                 checkpoint=checkpoints["full"] if policy == "checkpoint" else None,
                                 time_limit_s=args.time_limit, resolution=args.resolution, execute=args.execute,
                                 command=" ".join([Path(sys.executable).name, *sys.argv]))
        tables.append(render_table(run_eval(opts)))
        phases[f"closed loop {policy}"] = time.perf_counter() - t0
    total = time.perf_counter() - t_all

    n_train = sum(1 for _ in logs)
    print(f"bench_eval: {args.task}, {n_train} simulated episodes ({args.episodes} per variant, {args.seconds:g} s, "
          f"{args.resolution}), {args.steps} training steps per model (batch 16, CoT {args.max_cot_tokens} bytes), "
          f"{args.trials} closed-loop trials per variant and policy (eval seed {args.eval_seed}, time limit "
          f"{args.time_limit:g} s, {args.execute} actions per policy call)")
    print(f"command: {' '.join([Path(sys.executable).name, *sys.argv])}")
    print("\nopen loop (validation split):")
    print(render_open_loop(open_loop))
    print("\nclosed loop (the 'checkpoint' rows are the trained full model):")
    for t in tables:
        print(t)
        print()
    print("budget (wall seconds on this machine):")
    for k, v in phases.items():
        print(f"  {k:<28} {v:8.1f}")
    print(f"  {'total':<28} {total:8.1f}")
    if args.keep is None:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
