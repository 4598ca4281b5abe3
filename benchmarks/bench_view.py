"""Time to write the .rrd of one sample episode (`annotate view --save`), against a bare read of its work folder.

    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_view.py [--log sample_data/episodes/X.mcap]
        [--seconds 8] [--resolution 320x240] [--repeat 3]

Uses the sample episode (sample_data/episodes/*.mcap) when there is one, else simulates one (not
timed), and stages it through ingest, align, graph and cot (not timed). Then times, in the same run
on the same work folder: a bare pyarrow read of every Parquet file of the episode (the floor any
viewer pays), loading the episode into an ``EpisodeView``, and logging it into an .rrd file. Prints
the best of ``--repeat`` runs, the ratios, the real-time factor and the sizes.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

ROOT = Path(__file__).resolve().parent.parent


def bare_read(episode_dir: Path) -> int:
    import pyarrow.parquet as pq

    n = 0
    for p in sorted(episode_dir.rglob("*.parquet")):
        n += pq.read_table(p).nbytes
    return n


def main() -> None:
    from _common import episode_args

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--log", type=Path, default=None, help="an MCAP to view (default: the sample episode)")
    episode_args(ap)
    args = ap.parse_args()

    from _common import load, simulate, stage

    from annotator.view import ViewOptions, load_episode, open_recording
    from annotator.view.record import record_episode
    from annotator.workdir import Workdir

    cfg = load(args.task)
    tmp = Path(tempfile.mkdtemp(prefix="bench_view_"))
    try:
        log = args.log
        if log is None:
            samples = sorted((ROOT / "sample_data" / "episodes").glob("*.mcap"))
            if samples:
                log = samples[0]
            else:
                (log,) = simulate(tmp / "logs", task=args.task, seconds=args.seconds, resolution=args.resolution)
        work = Workdir(tmp / "work")
        episode = stage(log, cfg, work.root)
        ep_dir = work.episode_dir(episode)
        out = tmp / "episode.rrd"
        vopts = ViewOptions(work=work.root, episode=episode, save=out)
        t_bare, t_load, t_log = [], [], []
        ep = None
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            nbytes = bare_read(ep_dir)
            t1 = time.perf_counter()
            ep = load_episode(vopts)
            t2 = time.perf_counter()
            rec = open_recording(ep, vopts, save_to=out)
            record_episode(rec, ep)
            rec.flush()
            rec.disconnect()
            t3 = time.perf_counter()
            t_bare.append(t1 - t0)
            t_load.append(t2 - t1)
            t_log.append(t3 - t2)
        assert ep is not None
        bare, load, logt = min(t_bare), min(t_load), min(t_log)
        duration = (ep.stamp_ns[-1] - ep.stamp_ns[0]) / 1e9 if ep.num_frames > 1 else 0.0
        work_mb = sum(p.stat().st_size for p in ep_dir.rglob("*") if p.is_file()) / 1e6
        print(
            f"episode {episode}: {ep.num_frames} frames, {duration:.2f} s, cameras "
            f"{', '.join(c.name for c in ep.cameras)}, stages {', '.join(ep.stages)}"
        )
        print(f"bare read of the work folder   {bare * 1e3:8.1f} ms  ({nbytes / 1e6:.1f} MB in memory)")
        print(f"load EpisodeView               {load * 1e3:8.1f} ms  ({load / bare:.2f}x the bare read)")
        print(f"log + write .rrd               {logt * 1e3:8.1f} ms  ({logt / bare:.2f}x the bare read)")
        total = load + logt
        print(
            f"annotate view --save (total)   {total * 1e3:8.1f} ms  ({total / bare:.2f}x the bare read, "
            f"{duration / total if total else 0:.1f}x real time)"
        )
        print(
            f"sizes: work folder {work_mb:.1f} MB, .rrd {out.stat().st_size / 1e6:.1f} MB "
            f"({out.stat().st_size / 1e6 / work_mb:.2f}x)"
        )
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
