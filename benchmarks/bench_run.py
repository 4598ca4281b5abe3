"""`annotate run` throughput: episodes per minute (local and Ray, 1 and 2 workers), the end-to-end time
against the least work any converter must do, and the real-time factor.

The least work: one bare read of every log with mcap's reader plus one write of the same payload bytes
to Parquet with the shards' codec (zstd). Everything is measured side by side in one run.

    .venv/bin/python benchmarks/bench_run.py [--episodes 3] [--seconds 6] [--resolution 640x480]
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")

ROOT = Path(__file__).resolve().parent.parent


def least_work(logs: list[Path], out: Path) -> float:
    """Seconds for one bare read of the logs plus one zstd Parquet write of their payload bytes."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    from mcap.reader import make_reader

    t0 = time.perf_counter()
    for i, log in enumerate(logs):
        topics, times, payloads = [], [], []
        with open(log, "rb") as fh:
            for schema, channel, message in make_reader(fh).iter_messages():
                del schema
                topics.append(channel.topic)
                times.append(message.log_time)
                payloads.append(message.data)
        table = pa.table({"topic": topics, "log_time_ns": pa.array(times, pa.int64()), "data": pa.array(payloads, pa.binary())})
        pq.write_table(table, out / f"least_{i}.parquet", compression="zstd", row_group_size=64)
    return time.perf_counter() - t0


def timed_run(logs: list[Path], pipeline: Path, tmp: Path, executor: str, workers: int) -> float:
    from annotator.config import load_pipeline
    from annotator.executors import RunOptions, run_pipeline

    work, out = tmp / f"work_{executor}_{workers}", tmp / f"shards_{executor}_{workers}"
    shutil.rmtree(work, ignore_errors=True)
    shutil.rmtree(out, ignore_errors=True)
    cfg = load_pipeline(pipeline)
    t0 = time.perf_counter()
    res = run_pipeline(RunOptions(logs=tuple(logs), work=work, out=out, executor=executor, workers=workers), cfg)
    dt = time.perf_counter() - t0
    if not res.ok:
        print(res.render(), file=sys.stderr)
        raise SystemExit(1)
    return dt


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--resolution", default="640x480")
    ap.add_argument("--no-ray", action="store_true")
    args = ap.parse_args()

    from annotator.sim.generate import SimOptions, simulate

    tmp = Path(tempfile.mkdtemp(prefix="bench_run_"))
    try:
        logs = simulate(SimOptions.parse(task="food_preparation", variant=1, episodes=args.episodes,
                                         seconds=args.seconds, resolution=args.resolution, fmt="mcap", seed=0,
                                         out=tmp / "logs"))
        pipeline = ROOT / "pipelines" / "sim_food_preparation.toml"
        sim_seconds = args.episodes * args.seconds
        rows = []
        base = least_work(logs, tmp)
        executors = [("local", 1), ("local", 2)] + ([] if args.no_ray else [("ray", 1), ("ray", 2)])
        for ex, w in executors:
            dt = timed_run(logs, pipeline, tmp, ex, w)
            rows.append((ex, w, dt, args.episodes / dt * 60.0, dt / base, sim_seconds / dt))
        print(f"{args.episodes} episodes x {args.seconds:.0f} s, three {args.resolution} RGB-D cameras at 30 Hz + 150 Hz streams")
        print(f"least work (bare mcap read + zstd Parquet write of the payload): {base:.2f} s")
        print(f"{'executor':8s} {'workers':>7s} {'seconds':>8s} {'episodes/min':>13s} {'vs least work':>14s} {'x real time':>12s}")
        for ex, w, dt, epm, ratio, rt in rows:
            print(f"{ex:8s} {w:7d} {dt:8.2f} {epm:13.2f} {ratio:13.2f}x {rt:11.2f}x")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
