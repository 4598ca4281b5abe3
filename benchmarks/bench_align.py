"""Ingest + align of one simulated episode against a bare read of the same MCAP with mcap's reader.

    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_align.py [--seconds 8] [--resolution 320x240] [--repeat 3]

Simulates one episode (not timed), then times, in the same run and on the same file: a bare
``mcap.reader.make_reader(...).iter_messages()`` pass over every message (the floor any reader pays),
ingest of the episode, and align of the episode. Prints the best of ``--repeat`` runs and the ratios.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import shutil
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

ROOT = Path(__file__).resolve().parent.parent


def bare_read(path: Path) -> tuple[int, int]:
    from mcap.reader import make_reader

    n = size = 0
    with open(path, "rb") as fh:
        for _schema, _channel, message in make_reader(fh).iter_messages():
            n += 1
            size += len(message.data)
    return n, size


def main() -> None:
    from _common import episode_args

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    episode_args(ap)
    args = ap.parse_args()

    from _common import load, simulate

    from annotator.stages import align
    from annotator.stages.ingest import ingest_logs
    from annotator.workdir import Workdir

    cfg = load(args.task)
    tmp = Path(tempfile.mkdtemp(prefix="bench_align_"))
    try:
        (log,) = simulate(tmp / "logs", task=args.task, seconds=args.seconds, resolution=args.resolution)
        size_mb = log.stat().st_size / 1e6
        t_bare, t_ingest, t_align = [], [], []
        n_msgs = frames = 0
        for r in range(args.repeat):
            t0 = time.perf_counter()
            n_msgs, _ = bare_read(log)
            t_bare.append(time.perf_counter() - t0)

            work = Workdir(tmp / f"work{r}")
            t0 = time.perf_counter()
            ((episode, _stats),) = list(ingest_logs([log], cfg, work))
            t_ingest.append(time.perf_counter() - t0)

            t0 = time.perf_counter()
            with contextlib.redirect_stdout(io.StringIO()):  # the stage prints its summary
                stats = align.run(episode, cfg, work)
            t_align.append(time.perf_counter() - t0)
            frames = stats["frames"]
        bare, ing, ali = min(t_bare), min(t_ingest), min(t_align)
        print(f"episode: {args.seconds:g} s simulated at {args.resolution}, {log.name} {size_mb:.1f} MB, "
              f"{n_msgs} messages, {frames} frames (best of {args.repeat})")
        print(f"bare mcap read       {bare * 1e3:9.1f} ms  ({size_mb / bare:.0f} MB/s)")
        print(f"ingest               {ing * 1e3:9.1f} ms  = {ing / bare:6.1f} x bare read")
        print(f"align                {ali * 1e3:9.1f} ms  = {ali / bare:6.1f} x bare read "
              f"({frames / ali:.0f} frames/s)")
        print(f"ingest + align       {(ing + ali) * 1e3:9.1f} ms  = {(ing + ali) / bare:6.1f} x bare read")
        print("\n".join(stats["summary_lines"]))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
