"""The graph stage's claims, measured side by side in one run.

1. Forward kinematics: batched pytorch-kinematics (all frames, one call, float64) vs per-frame
   yourdfpy on the simulated robot: configurations per second and the ratio, and their agreement.
2. Object-node accuracy against the simulator's true object centres, per depth mode (center = the
   paper's centre pixel, median, centroid = the default), at each resolution, with and without the
   sim detector's noise model: median and p95 error (mm), resting and moving (carried) objects apart.
3. Graph-stage wall time per episode.

    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_graph.py [--resolutions 320x240,640x480] [--seconds 6]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")

PIPELINE = ROOT / "pipelines" / "sim_food_preparation.toml"
NOISE = {"box_jitter_px": 2.0, "miss_rate": 0.05, "false_positive_rate": 0.2, "seed": 1}


def bench_fk(n_batch: int, n_ref: int) -> None:
    import yourdfpy

    from annotator.config import load_pipeline
    from annotator.kinematics import RobotModel

    cfg = load_pipeline(PIPELINE)
    model = RobotModel.from_config(cfg.robot)
    links = list(model.graph_layout().links)
    rng = np.random.default_rng(0)
    q = rng.uniform(-1.5, 1.5, (n_batch, len(cfg.robot.joints)))
    model.positions(q[:10], links)  # warm-up
    t0 = time.perf_counter()
    ours = model.positions(q, links)
    t_batch = time.perf_counter() - t0
    ref = yourdfpy.URDF.load(str(cfg.robot.urdf), load_meshes=False, load_collision_meshes=False)
    t0 = time.perf_counter()
    worst = 0.0
    for f in range(n_ref):
        ref.update_cfg({n: float(v) for n, v in zip(cfg.robot.joints, q[f], strict=True)})
        p = np.array([ref.get_transform(link, cfg.robot.base_frame)[:3, 3] for link in links])
        worst = max(worst, float(np.abs(p - ours[f]).max()))
    t_ref = time.perf_counter() - t0
    ours_rate, ref_rate = n_batch / t_batch, n_ref / t_ref
    print(f"FK, {len(links)} links of the bimanual Panda:")
    print(f"  batched pytorch-kinematics float64: {n_batch} configs in {t_batch * 1e3:.1f} ms = {ours_rate:,.0f}/s")
    print(f"  per-frame yourdfpy:                 {n_ref} configs in {t_ref * 1e3:.1f} ms = {ref_rate:,.0f}/s")
    print(f"  ratio {ours_rate / ref_rate:.0f}x; max |difference| {worst:.2e} m")


def simulate(res: str, seconds: float, out: Path) -> Path:
    """A work folder with one simulated episode aligned (reused when --keep already holds one)."""
    from _common import load, stage
    from _common import simulate as sim

    from annotator.workdir import Workdir

    if (out / "work" / "episodes").is_dir() and Workdir(out / "work").episodes():  # --keep: reuse
        return out / "work"
    (log,) = sim(out / "logs", seconds=seconds, resolution=res)
    stage(log, load(), out / "work", upto="align")
    return out / "work"


def bench_accuracy(resolutions: list[str], seconds: float, keep: Path | None) -> None:
    from annotator.config import DetectorNoiseConfig, load_pipeline
    from annotator.perception.evaluation import evaluate_objects
    from annotator.stages.runner import run_stage
    from annotator.workdir import Workdir

    base = load_pipeline(PIPELINE)
    tmp = Path(tempfile.mkdtemp(prefix="bench_graph_")) if keep is None else keep
    rows = []
    try:
        for res in resolutions:
            t0 = time.perf_counter()
            src = simulate(res, seconds, tmp / res)
            print(f"[{res}] simulated + ingested + aligned in {time.perf_counter() - t0:.0f} s", flush=True)
            for noise_name, noise in (("none", DetectorNoiseConfig()),
                                      ("jitter2px+miss5%+fp0.2", DetectorNoiseConfig(**NOISE))):  # type: ignore[arg-type]
                # "centroid-cam": the default mode with the held-object rule off (grasp_radius_m = 0), so
                # a carried object's node comes from the depth image alone, not from the gripper's FK.
                for mode in ("center", "median", "centroid", "centroid-cam"):
                    dst = tmp / res / f"g_{mode}_{noise_name[:4]}"
                    shutil.rmtree(dst, ignore_errors=True)
                    shutil.copytree(src, dst)
                    work = Workdir(dst)
                    (episode,) = work.episodes()
                    graph_cfg = dataclasses.replace(base.graph, depth=mode.split("-")[0], noise=noise)  # type: ignore[arg-type]
                    if mode == "centroid-cam":
                        graph_cfg = dataclasses.replace(graph_cfg, grasp_radius_m=0.0)
                    cfg = dataclasses.replace(base, graph=graph_cfg)
                    t0 = time.perf_counter()
                    res_stats = run_stage("graph", episode, cfg, work, force=True)
                    dt = time.perf_counter() - t0
                    ev = evaluate_objects(work, episode)
                    r, m = ev.summary(False), ev.summary(True)
                    rows.append((res, noise_name, mode, r, m, dt, res_stats.stats["frames"], ev.missed))
                    print(f"  {mode:8s} noise={noise_name}: graph {dt:.1f} s", flush=True)
    finally:
        if keep is None:
            shutil.rmtree(tmp, ignore_errors=True)
    print()
    print("Object-node error vs the true object centre (mm), food_preparation v1, seed 0, "
          f"{seconds:g} s episodes; resting / moving (carried) objects")
    print(f"{'resolution':10s} {'detector noise':24s} {'mode':12s} {'rest med':>8s} {'rest p95':>8s} "
          f"{'move med':>8s} {'move p95':>8s} {'n rest':>6s} {'n move':>6s} {'missed':>6s} {'graph s':>7s}")
    for res, noise_name, mode, r, m, dt, _frames, missed in rows:
        print(f"{res:10s} {noise_name:24s} {mode:12s} {r['median_mm']:8.1f} {r['p95_mm']:8.1f} {m['median_mm']:8.1f} "
              f"{m['p95_mm']:8.1f} {r['n']:6d} {m['n']:6d} {missed:6d} {dt:7.1f}")
    print("(graph s: wall time of the graph stage for the whole episode, "
          f"{rows[0][6] if rows else 0} frames at 30 Hz)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--resolutions", default="320x240,640x480")
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--fk-batch", type=int, default=10_000)
    ap.add_argument("--fk-ref", type=int, default=500)
    ap.add_argument("--keep", type=Path, default=None,
                    help="keep the work folders here (and reuse the simulated episodes found there)")
    ap.add_argument("--skip-accuracy", action="store_true")
    args = ap.parse_args()
    bench_fk(args.fk_batch, args.fk_ref)
    if not args.skip_accuracy:
        bench_accuracy([r for r in args.resolutions.split(",") if r], args.seconds, args.keep)


if __name__ == "__main__":
    main()
