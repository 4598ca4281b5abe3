"""RGB-only object nodes (``[graph] depth = "plane"``) beside the depth modes, against the simulator's truth.

One simulated episode per task is ingested and aligned twice: with the head camera's depth (for the
depth modes center, median, centroid) and with the head depth left out of the pipeline entirely
(``[cameras.head] depth = ""``: ingest, align and graph never see it) for the plane mode, fitted as
upright cylinders and as ellipsoids. Printed: median and p95 error (mm) of the object nodes from the true
object centres, resting and carried objects apart, and per object class for the plane mode.

    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_rgbonly.py [--resolution 320x240] [--seconds 6]
        [--tasks food_preparation,outfit_selection] [--keep DIR]
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")

# Height (m) of the surface each task's objects rest on, in the base frame (annotator.sim.tasks).
SUPPORT_Z = {"food_preparation": 0.75, "outfit_selection": 0.83}


def rgb_only(cfg: Any, support_z: float, shape: str) -> Any:
    cams = dict(cfg.cameras)
    cams[cfg.graph.camera] = dataclasses.replace(cams[cfg.graph.camera], depth="")
    graph = dataclasses.replace(cfg.graph, depth="plane", support_z_m=support_z, plane_shape=shape)
    return dataclasses.replace(cfg, cameras=cams, graph=graph)


def run(task: str, res: str, seconds: float, tmp: Path) -> list[tuple[str, str, dict[str, Any], dict[str, Any],
                                                                       dict[str, tuple[float, float]]]]:
    from _common import load, simulate, stage

    from annotator.perception.evaluation import evaluate_objects
    from annotator.stages.runner import run_stage
    from annotator.workdir import Workdir

    base = load(task)
    logs = sorted((tmp / task / "logs").glob("*.mcap"))
    if not logs:
        logs = simulate(tmp / task / "logs", task=task, seconds=seconds, resolution=res)
    rows = []
    variants: list[tuple[str, Any, str]] = [(m, dataclasses.replace(base, graph=dataclasses.replace(
        base.graph, depth=m)), "depth") for m in ("center", "median", "centroid")]
    variants += [(f"plane-{s}", rgb_only(base, SUPPORT_Z[task], s), "rgb") for s in ("cylinder", "ellipsoid")]
    staged: dict[str, Path] = {}
    for name, cfg, kind in variants:
        if kind not in staged:
            t0 = time.perf_counter()
            dst = tmp / task / f"work_{kind}"
            if not (dst / "episodes").is_dir():
                stage(logs[0], cfg, dst, upto="align")
            staged[kind] = dst
            print(f"[{task}] {kind}: ingested + aligned in {time.perf_counter() - t0:.0f} s", flush=True)
        work = Workdir(staged[kind])
        (episode,) = work.episodes()
        run_stage("graph", episode, cfg, work, force=True)
        ev = evaluate_objects(work, episode)
        per: dict[str, list[float]] = collections.defaultdict(list)
        for e in ev.errors:
            if e.valid and not e.moving:
                per[e.label].append(e.error_m)
        per_label = {k: (float(np.median(v) * 1000), float(np.percentile(v, 95) * 1000)) for k, v in sorted(per.items())}
        rows.append((task, name, ev.summary(False), ev.summary(True), per_label))
        print(f"  {name}: done", flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--resolution", default="320x240")
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--tasks", default="food_preparation,outfit_selection")
    ap.add_argument("--keep", type=Path, default=None, help="keep the logs and work folders here (and reuse them)")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench_rgbonly_")) if args.keep is None else args.keep
    rows = []
    try:
        for task in [t for t in args.tasks.split(",") if t]:
            rows += run(task, args.resolution, args.seconds, tmp)
    finally:
        if args.keep is None:
            shutil.rmtree(tmp, ignore_errors=True)
    print()
    print(f"Object-node error vs the true object centre (mm), v1 seed 0, {args.seconds:g} s at {args.resolution}, "
          "sim detector without noise; plane modes with the head depth left out of the pipeline")
    print(f"{'task':18s} {'mode':16s} {'rest med':>8s} {'rest p95':>8s} {'move med':>8s} {'move p95':>8s} "
          f"{'n rest':>6s} {'n move':>6s} {'invalid':>7s}")
    for task, name, r, m, _per in rows:
        print(f"{task:18s} {name:16s} {r['median_mm']:8.1f} {r['p95_mm']:8.1f} {m['median_mm']:8.1f} {m['p95_mm']:8.1f} "
              f"{r['n']:6d} {m['n']:6d} {r['invalid'] + m['invalid']:7d}")
    print()
    print("Resting objects per class, median / p95 (mm)")
    for task, name, _r, _m, per in rows:
        print(f"{task:18s} {name:16s} " + "  ".join(f"{k} {a:.0f}/{b:.0f}" for k, (a, b) in per.items()))


if __name__ == "__main__":
    main()
