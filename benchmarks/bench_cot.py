"""The cot stage (template generator): time per episode, against a bare read of its inputs and the graph stage.

    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_cot.py [--seconds 8] [--resolution 320x240] [--repeat 3]
    .venv/bin/python benchmarks/bench_cot.py --work W      # every episode of an existing work folder (graph done)

Simulates one episode and runs ingest, align and graph (graph timed once, for scale), then times in
the same run, best of ``--repeat``: a bare ``pyarrow.parquet.read_table`` of graph.parquet and
frames.parquet (the floor any reader pays), and the whole cot stage (``annotator.stages.cot.run``),
with its parts: reading into typed views, the episode analysis (feasibility, grasps, plan), the
records and their rendered text. Prints milliseconds and the ratios.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, TypeVar

if TYPE_CHECKING:
    from annotator.config import PipelineConfig
    from annotator.workdir import Workdir

T = TypeVar("T")

os.environ.setdefault("MUJOCO_GL", "egl")

ROOT = Path(__file__).resolve().parent.parent


def best(fn: Callable[[], T], repeat: int) -> tuple[float, T]:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return min(times), out


def bench_episode(work: Workdir, cfg: PipelineConfig, episode: str, repeat: int) -> dict[str, float]:
    import pyarrow.parquet as pq

    from annotator.cot.build import analyse, build_record, template_language
    from annotator.cot.inputs import load_inputs
    from annotator.cot.render import render_text
    from annotator.cot.template import Phraser
    from annotator.stages import cot

    graph = work.stage_dir(episode, "graph") / "graph.parquet"
    frames = work.stage_dir(episode, "align") / "frames.parquet"
    t_bare, _ = best(lambda: (pq.read_table(graph), pq.read_table(frames)), repeat)
    t_load, inputs = best(lambda: load_inputs(episode, graph, frames, cfg), repeat)
    t_an, an = best(lambda: analyse(inputs, cfg), repeat)

    def records() -> list[str]:
        out = []
        for t in range(inputs.n_frames):
            rec = build_record(inputs, cfg, an, t, template_language(inputs, cfg, an, t))
            out.append(render_text(rec, inputs.arms, Phraser(0, episode, t)) + rec.to_json())
        return out

    t_rec, _ = best(records, repeat)
    t_stage, stats = best(lambda: cot.run(episode, cfg, work), repeat)
    assert isinstance(stats, dict)
    return {"frames": float(stats["frames"]), "bare": t_bare, "load": t_load, "analyse": t_an,
            "records": t_rec, "stage": t_stage}


def report(name: str, r: dict[str, float], graph_s: float | None) -> None:
    n, bare, stage = r["frames"], r["bare"], r["stage"]
    print(f"{name}: {n:.0f} frames")
    print(f"  bare parquet read of graph + frames {bare * 1e3:8.1f} ms")
    print(f"  cot: read into typed views          {r['load'] * 1e3:8.1f} ms  = {r['load'] / bare:5.1f} x bare read")
    print(f"  cot: analysis (feasibility, grasps) {r['analyse'] * 1e3:8.1f} ms")
    print(f"  cot: records + text                 {r['records'] * 1e3:8.1f} ms  ({r['records'] / n * 1e6:.0f} us/frame)")
    print(f"  cot stage (incl. write)             {stage * 1e3:8.1f} ms  = {stage / bare:5.1f} x bare read, "
          f"{stage / n * 1e3:.2f} ms/frame, {n / 30.0 / stage:.0f}x real time at 30 Hz")
    if graph_s is not None:
        print(f"  graph stage (once, for scale)       {graph_s * 1e3:8.1f} ms  -> cot = {stage / graph_s:.3f} x graph")


def main() -> None:
    from _common import episode_args

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    episode_args(ap)
    ap.add_argument("--work", type=Path, default=None, help="an existing work folder (graph done) instead")
    args = ap.parse_args()

    from annotator.config import load_pipeline
    from annotator.workdir import Workdir

    if args.work is not None:
        work = Workdir(args.work)
        cfg = work.load_pipeline()
        for ep in work.episodes():
            if work.done_record(ep, "graph"):
                report(ep, bench_episode(work, cfg, ep, args.repeat), None)
        return

    from _common import simulate, stage

    cfg = load_pipeline(ROOT / "pipelines" / f"sim_{args.task}.toml")
    tmp = Path(tempfile.mkdtemp(prefix="bench_cot_"))
    try:
        (log,) = simulate(tmp / "logs", task=args.task, seconds=args.seconds, resolution=args.resolution)
        work = Workdir(tmp / "work")
        ep = stage(log, cfg, work.root, upto="align")
        t0 = time.perf_counter()
        stage(log, cfg, work.root, upto="graph")  # align is current: this times the graph stage
        elapsed = time.perf_counter() - t0
        print(f"episode: {args.seconds:g} s of {args.task} simulated at {args.resolution} (best of {args.repeat})")
        report(ep, bench_episode(work, cfg, ep, args.repeat), elapsed)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
