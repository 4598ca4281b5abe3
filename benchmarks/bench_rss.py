"""Peak memory of `annotate run` against episode length: a short and a 10x longer simulated episode.

Each run is `annotate run --workers 1` (every stage and the shard writer in one process) in a fresh
subprocess on an empty work folder; its peak RSS is the process's ``ru_maxrss`` (os.wait4). The target
(issue #17): the long episode's peak at most 1.3x the short one's. The runs alternate, --repeat times;
medians are printed.

    .venv/bin/python benchmarks/bench_rss.py [--seconds 6] [--factor 10] [--resolution 320x240]
        [--repeat 1] [--logs DIR (reuse simulated logs)]
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import ROOT, pipeline_path, simulate

os.environ.setdefault("MUJOCO_GL", "egl")


def peak_rss_mb(log: Path, tmp: Path) -> tuple[float, float]:
    """(peak RSS in MB, wall seconds) of `annotate run --workers 1` on ``log``."""
    work, out = tmp / "work", tmp / "shards"
    shutil.rmtree(work, ignore_errors=True)
    shutil.rmtree(out, ignore_errors=True)
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    t0 = time.perf_counter()
    proc = subprocess.Popen(
        [sys.executable, "-m", "annotator.cli", "run", str(log), "-p", str(pipeline_path()), "-w", str(work),
         "-o", str(out), "--workers", "1"],
        cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )
    _pid, status, usage = os.wait4(proc.pid, 0)
    dt = time.perf_counter() - t0
    if os.waitstatus_to_exitcode(status) != 0:
        err = proc.stderr.read().decode() if proc.stderr else ""
        raise SystemExit(f"annotate run failed on {log}:\n{err}")
    return usage.ru_maxrss / 1024.0, dt  # Linux: KiB


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--factor", type=int, default=10)
    ap.add_argument("--resolution", default="320x240")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--logs", type=Path, default=None, help="a folder for the simulated logs (kept, reused)")
    args = ap.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="bench_rss_"))
    try:
        root = args.logs or tmp / "logs"
        lengths = [args.seconds, args.seconds * args.factor]
        logs = {}
        for s in lengths:
            folder = root / f"s{s:g}_{args.resolution}"
            found = sorted(folder.glob("*.mcap"))
            logs[s] = found[0] if found else simulate(folder, seconds=s, resolution=args.resolution)[0]
        rss: dict[float, list[float]] = {s: [] for s in lengths}
        wall: dict[float, list[float]] = {s: [] for s in lengths}
        for _ in range(args.repeat):
            for s in lengths:
                mb, dt = peak_rss_mb(logs[s], tmp)
                rss[s].append(mb)
                wall[s].append(dt)
        short, long_ = (statistics.median(rss[s]) for s in lengths)
        print(f"annotate run --workers 1, one simulated episode, three {args.resolution} RGB-D cameras; "
              f"median of {args.repeat}")
        print(f"{'episode':>10s} {'MB of MCAP':>11s} {'peak RSS MB':>12s} {'seconds':>8s}")
        for s in lengths:
            print(f"{s:9g}s {logs[s].stat().st_size / 1e6:11.0f} {statistics.median(rss[s]):12.0f} "
                  f"{statistics.median(wall[s]):8.1f}")
        print(f"peak RSS {lengths[1]:g} s / {lengths[0]:g} s: {long_ / short:.2f}x (target <= 1.3x)")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
