"""Simulator throughput: simulated seconds per wall-clock second at 320x240 and 640x480.

Runs short Food Preparation episodes side by side in one process (same machine state) and prints a
table: resolution, simulated seconds, wall seconds, the ratio, and the log size per simulated second.
``python benchmarks/bench_sim.py [--seconds 2] [--format mcap]``
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")


def _size(path: Path) -> int:
    return (
        sum(p.stat().st_size for p in path.rglob("*") if p.is_file())
        if path.is_dir()
        else path.stat().st_size
    )


def main() -> None:
    from annotator.sim.generate import SimOptions, simulate

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--format", default="mcap")
    ap.add_argument("--resolutions", nargs="+", default=["320x240", "640x480"])
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench_sim_"))
    try:
        # warm-up: imports, EGL context, typestore
        simulate(
            SimOptions.parse(
                task="food_preparation",
                variant=1,
                episodes=1,
                seconds=0.5,
                resolution="64x48",
                fmt=args.format,
                seed=0,
                out=tmp / "warmup",
            )
        )
        rows = []
        for res in args.resolutions:
            opts = SimOptions.parse(
                task="food_preparation",
                variant=1,
                episodes=1,
                seconds=args.seconds,
                resolution=res,
                fmt=args.format,
                seed=0,
                out=tmp / res,
            )
            t0, c0 = time.perf_counter(), time.process_time()
            (path,) = simulate(opts)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            rows.append((res, args.seconds, wall, cpu, _size(path) / args.seconds / 1e6))
        print(
            f"simulator throughput ({args.format}, 3 RGB-D cameras + segmentation at 30 Hz, 150 Hz control)"
        )
        print(
            f"{'resolution':>10} {'sim s':>6} {'wall s':>7} {'cpu s':>7} {'sim s/wall s':>13} {'sim s/cpu s':>12} "
            f"{'MB/sim s':>9}"
        )
        for res, sim_s, wall, cpu, mb in rows:
            print(
                f"{res:>10} {sim_s:>6.1f} {wall:>7.2f} {cpu:>7.2f} {sim_s / wall:>13.3f} {sim_s / cpu:>12.3f} {mb:>9.2f}"
            )
        if len(rows) > 1:
            print(f"throughput {rows[0][0]} / {rows[1][0]}: {rows[1][2] / rows[0][2]:.2f}x (wall)")
        print("cpu s counts every thread of this process (the EGL software rasteriser included)")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
