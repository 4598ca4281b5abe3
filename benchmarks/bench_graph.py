"""The graph stage's claims, measured side by side in one run.

1. Forward kinematics: batched pytorch-kinematics (all frames, one call, float64) vs per-frame
   yourdfpy on the simulated robot: configurations per second and the ratio, and their agreement.
2. Object-node accuracy against the simulator's true object centres, per depth mode (center = the
   paper's centre pixel, median, centroid = the default; centroid-cam = centroid without the held-object
   rule), with and without temporal fusion ([graph] temporal = causal / none), at each resolution, with
   perfect detections and with a detector-like noise model (box-edge jitter, misses, false boxes):
   median and p95 error (mm), resting and moving (carried) objects apart.
3. Graph-stage CPU per frame (the whole stage: inputs, FK, detection, depth, tracking, calibration
   check, writing) beside a bare decode of the same depth images, in one run, alternating, median of
   --repeat runs (the numba kernels compiled and the imports done before).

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
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")

PIPELINE = ROOT / "pipelines" / "sim_food_preparation.toml"
# Detector-like noise (issue 16): σ = 3 px box-edge jitter, 10 % missed, 0.2 false boxes per frame with
# scores in [0.3, 0.6].
NOISE = {"box_jitter_px": 3.0, "miss_rate": 0.1, "false_positive_rate": 0.2, "false_positive_scores": (0.3, 0.6),
         "seed": 1}
NOISE_NAME = "jitter3px+miss10%+fp0.2"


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


def bench_accuracy(resolutions: list[str], seconds: float, keep: Path | None, repeat: int,
                   speed_only: bool = False) -> None:
    from annotator.config import DetectorNoiseConfig, load_pipeline
    from annotator.perception.evaluation import evaluate_objects
    from annotator.stages.runner import run_stage
    from annotator.workdir import Workdir

    base = load_pipeline(PIPELINE)
    tmp = Path(tempfile.mkdtemp(prefix="bench_graph_")) if keep is None else keep
    rows = []
    speed = []
    try:
        for res in resolutions:
            t0 = time.perf_counter()
            src = simulate(res, seconds, tmp / res)
            print(f"[{res}] simulated + ingested + aligned in {time.perf_counter() - t0:.0f} s", flush=True)
            speed.append((res, *bench_speed(src, base, repeat)))
            if speed_only:
                continue
            for noise_name, noise in (("perfect", DetectorNoiseConfig()),
                                      (NOISE_NAME, DetectorNoiseConfig(**NOISE))):  # type: ignore[arg-type]
                # "centroid-cam": the default mode with the held-object rule off (grasp_radius_m = 0), so
                # a carried object's node comes from the depth image alone, not from the gripper's FK.
                for mode in ("center", "median", "centroid", "centroid-cam"):
                    for temporal in ("causal", "none"):
                        dst = tmp / res / f"g_{mode}_{noise_name[:4]}_{temporal}"
                        shutil.rmtree(dst, ignore_errors=True)
                        shutil.copytree(src, dst)
                        work = Workdir(dst)
                        (episode,) = work.episodes()
                        graph_cfg = dataclasses.replace(base.graph, depth=mode.split("-")[0], noise=noise,  # type: ignore[arg-type]
                                                        temporal=temporal)
                        if mode == "centroid-cam":
                            graph_cfg = dataclasses.replace(graph_cfg, grasp_radius_m=0.0)
                        cfg = dataclasses.replace(base, graph=graph_cfg)
                        t0 = time.perf_counter()
                        res_stats = run_stage("graph", episode, cfg, work, force=True)
                        dt = time.perf_counter() - t0
                        ev = evaluate_objects(work, episode)
                        r, m = ev.summary(False), ev.summary(True)
                        rows.append((res, noise_name, mode, temporal, r, m, dt, res_stats.stats["frames"], ev.missed,
                                     ev.unmatched_nodes))
                        print(f"  {mode:12s} {temporal:6s} {noise_name}: graph {dt:.1f} s", flush=True)
                        if keep is None:
                            shutil.rmtree(dst, ignore_errors=True)
    finally:
        if keep is None:
            shutil.rmtree(tmp, ignore_errors=True)
    if rows:
        print_accuracy(rows, seconds)
    print()
    print(f"Graph stage, CPU per frame (default config, perfect detections), median of {repeat} runs, "
          "beside a bare decode of the same depth images:")
    for res, frames, stage_ms, decode_ms in speed:
        print(f"  {res:8s} {frames} frames: graph stage {stage_ms:6.2f} ms/frame, bare depth decode "
              f"{decode_ms:5.2f} ms/frame, ratio {stage_ms / decode_ms:4.1f}x")


def print_accuracy(rows: list[Any], seconds: float) -> None:
    print()
    print("Object-node error vs the true object centre (mm), food_preparation v1, seed 0, "
          f"{seconds:g} s episodes; resting / moving (carried) objects")
    print(f"{'resolution':10s} {'detections':24s} {'mode':12s} {'temporal':8s} {'rest med':>8s} {'rest p95':>8s} "
          f"{'move med':>8s} {'move p95':>8s} {'n rest':>6s} {'n move':>6s} {'missed':>6s} {'extra':>5s}")
    for res, noise_name, mode, temporal, r, m, _dt, _frames, missed, extra in rows:
        print(f"{res:10s} {noise_name:24s} {mode:12s} {temporal:8s} {r['median_mm']:8.1f} {r['p95_mm']:8.1f} "
              f"{m['median_mm']:8.1f} {m['p95_mm']:8.1f} {r['n']:6d} {m['n']:6d} {missed:6d} {extra:5d}")
    print("(missed: (frame, object) pairs with no node of the object's label; extra: further nodes of a label, "
          "e.g. false boxes that became nodes)")


def bench_speed(src: Path, cfg: object, repeat: int) -> tuple[int, float, float]:
    """(frames, graph-stage CPU ms per frame, bare depth-decode CPU ms per frame): medians of ``repeat``
    alternating runs on a copy of ``src``, after one warm-up run (imports, compiled kernels)."""
    from annotator.perception.inputs import frame_images, load_graph_inputs
    from annotator.stages.runner import run_stage
    from annotator.workdir import Workdir

    dst = src.parent / "speed"
    shutil.rmtree(dst, ignore_errors=True)
    shutil.copytree(src, dst)
    work = Workdir(dst)
    (episode,) = work.episodes()
    run_stage("graph", episode, cfg, work, force=True)  # type: ignore[arg-type]
    inp = load_graph_inputs(episode, cfg, work)  # type: ignore[arg-type]
    frames = len(inp.frame_index)
    cam = cfg.graph.camera  # type: ignore[attr-defined]

    def decode() -> None:
        images = frame_images(inp, cfg, cam)  # type: ignore[arg-type]
        for f in range(frames):
            images(f).depth  # noqa: B018 - decodes

    stage_s, decode_s = [], []
    for _ in range(repeat):
        t0 = time.process_time()
        run_stage("graph", episode, cfg, work, force=True)  # type: ignore[arg-type]
        stage_s.append(time.process_time() - t0)
        t0 = time.process_time()
        decode()
        decode_s.append(time.process_time() - t0)
    shutil.rmtree(dst, ignore_errors=True)
    return frames, float(np.median(stage_s)) / frames * 1e3, float(np.median(decode_s)) / frames * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--resolutions", default="320x240,640x480")
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--fk-batch", type=int, default=10_000)
    ap.add_argument("--fk-ref", type=int, default=500)
    ap.add_argument("--keep", type=Path, default=None,
                    help="keep the work folders here (and reuse the simulated episodes found there)")
    ap.add_argument("--repeat", type=int, default=5, help="runs of the per-frame CPU measurement")
    ap.add_argument("--skip-accuracy", action="store_true", help="FK only")
    ap.add_argument("--speed-only", action="store_true", help="FK and the per-frame CPU, no accuracy table")
    args = ap.parse_args()
    bench_fk(args.fk_batch, args.fk_ref)
    if not args.skip_accuracy:
        bench_accuracy([r for r in args.resolutions.split(",") if r], args.seconds, args.keep, args.repeat,
                       args.speed_only)


if __name__ == "__main__":
    main()
