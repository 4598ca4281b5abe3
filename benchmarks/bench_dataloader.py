"""Training dataloader throughput: samples/s with 0 and 2 DataLoader workers, and where the time goes.

Builds shards from a synthetic work folder (tests/_synthetic.py: 3 cameras of real JPEGs at
320x240 by default), then, side by side in one run:
- samples/s through ``DataLoader(ShardDataset, batch_size=16, collate)`` with 0 and with 2 workers;
- in-process, the split of one pass into reading row groups, decoding+resizing images and the rest
  of the transform (normalisation, tokenisation), i.e. the share of time spent decoding images;
- the decode cost with and without libjpeg's DCT downscaling (IMREAD_REDUCED_COLOR_*).
Run: .venv/bin/python benchmarks/bench_dataloader.py [--width 320 --height 240 --samples 600]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--frames", type=int, default=90)
    ap.add_argument("--samples", type=int, default=600)
    args = ap.parse_args()

    import cv2
    import numpy as np
    import torch
    from _synthetic import make_work
    from torch.utils.data import DataLoader

    from annotator.shards.builder import build_shards
    from annotator.train.dataset import DatasetOptions, ShardDataset, collate

    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        s = make_work(
            Path(tmp),
            n_episodes=args.episodes,
            frames=args.frames,
            width=args.width,
            height=args.height,
            row_group_rows=64,
        )
        out = Path(tmp) / "S"
        build_shards(s.work, s.cfg, s.episodes, out)
        opts = DatasetOptions(split="all", shuffle_buffer=128)
        print(
            f"shards: {args.episodes} episodes x {args.frames} frames, 3 cameras {args.width}x{args.height} JPEG, "
            f"model input {opts.image_size[0]}x{opts.image_size[1]}"
        )

        rates = {}
        for workers in (0, 2):
            ds = ShardDataset(out, opts)
            loader = DataLoader(ds, batch_size=16, collate_fn=collate, num_workers=workers)
            it = iter(loader)
            next(it)  # start-up (worker processes, first row groups) is not counted
            n, t = 0, time.perf_counter()
            while n < args.samples:
                n += next(it)["state"].shape[0]
            rates[workers] = n / (time.perf_counter() - t)
            del it
        print(
            f"samples/s  workers=0: {rates[0]:8.1f}   workers=2: {rates[2]:8.1f}   ratio {rates[2] / rates[0]:.2f}x"
        )

        ds = ShardDataset(out, DatasetOptions(split="all", shuffle_buffer=0, loop=False))
        t0 = time.perf_counter()
        rows = list(ds.raw_rows())
        t_read = time.perf_counter() - t0
        tr = ds.transform
        t0 = time.perf_counter()
        for r in rows:
            for c in tr.cameras:
                tr.image(r["images"][c], tr.source_sizes[c])
        t_img = time.perf_counter() - t0
        t0 = time.perf_counter()
        for r in rows:
            tr(r)
        t_all = time.perf_counter() - t0
        total = t_read + t_all
        print(
            f"one pass over {len(rows)} rows: read row groups {t_read:.3f} s, transform {t_all:.3f} s "
            f"(of which image decode+resize {t_img:.3f} s)"
        )
        print(
            f"share of time decoding images: {t_img / total:.0%} (reading {t_read / total:.0%}, "
            f"rest of transform {(t_all - t_img) / total:.0%})"
        )

        jpegs = [r["images"]["head"] for r in rows[:100] if r["images"]["head"] is not None]
        w, h = opts.image_size

        def full() -> None:
            for b in jpegs:
                cv2.resize(
                    cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR),
                    (w, h),
                    interpolation=cv2.INTER_AREA,
                )

        def reduced() -> None:
            for b in jpegs:
                tr.image(b, tr.source_sizes["head"])

        times = {}
        for name, fn in (("full decode + resize", full), ("DCT-reduced decode (used)", reduced)):
            t0 = time.perf_counter()
            fn()
            times[name] = (time.perf_counter() - t0) / len(jpegs) * 1000
        base = times["full decode + resize"]
        for name, ms in times.items():
            print(f"{name:28s} {ms:6.3f} ms/image  ({base / ms:.2f}x faster than full)")


if __name__ == "__main__":
    main()
