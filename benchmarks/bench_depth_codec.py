"""Depth storage in shards: PNG re-encoding vs the raw uint16 array in a zstd-compressed Parquet column.

Prints, for a 640x480 uint16 depth image of a rendered-looking scene (smooth planes + objects + noise),
the encode/decode time per frame and the bytes of each choice, measured side by side in one run:
- png level 1 and 3 (cv2.imencode / imdecode),
- zstd level 3 of the raw array (what a zstd Parquet column does to it), and the Parquet round trip.
Run: .venv/bin/python benchmarks/bench_depth_codec.py
"""

from __future__ import annotations

import io
import time

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import zstandard


def scene(seed: int, h: int = 480, w: int = 640) -> np.ndarray:
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    d = 800 + 0.9 * yy + 0.1 * xx  # a tilted table plane, mm
    for _ in range(6):
        cy, cx, r = rng.integers(50, h - 50), rng.integers(50, w - 50), rng.integers(15, 60)
        d = np.where((yy - cy) ** 2 + (xx - cx) ** 2 < r * r, d - rng.integers(30, 120), d)
    d = d + rng.normal(0, 1.5, d.shape)
    return np.clip(d, 0, 65535).astype(np.uint16)


def timed(fn, n: int) -> float:  # type: ignore[no-untyped-def]
    t = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t) / n * 1000


def main() -> None:
    frames = [scene(i) for i in range(8)]
    n = 8
    raw = frames[0].nbytes
    print(f"640x480 uint16 depth, raw {raw / 1e3:.0f} kB per frame, mean over {n} frames")
    rows = []
    for level in (1, 3):
        enc = [cv2.imencode(".png", f, [cv2.IMWRITE_PNG_COMPRESSION, level])[1].tobytes() for f in frames]
        te = timed(
            lambda level=level: [
                cv2.imencode(".png", f, [cv2.IMWRITE_PNG_COMPRESSION, level]) for f in frames
            ],
            1,
        ) / len(frames)
        td = timed(
            lambda enc=enc: [cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_UNCHANGED) for b in enc], 1
        ) / len(frames)
        rows.append((f"png level {level}", te, td, np.mean([len(b) for b in enc])))
    cz = zstandard.ZstdCompressor(level=3)
    dz = zstandard.ZstdDecompressor()
    enc = [cz.compress(f.tobytes()) for f in frames]
    te = timed(lambda: [cz.compress(f.tobytes()) for f in frames], 1) / len(frames)
    td = timed(lambda: [np.frombuffer(dz.decompress(b), "<u2") for b in enc], 1) / len(frames)
    rows.append(("zstd-3 raw array", te, td, np.mean([len(b) for b in enc])))
    table = pa.table({"d": pa.array([f.tobytes() for f in frames], pa.binary())})

    def parquet_write() -> bytes:
        buf = io.BytesIO()
        pq.write_table(table, buf, compression="zstd", compression_level=3, use_dictionary=False)
        return buf.getvalue()

    blob = parquet_write()
    te = timed(parquet_write, 2) / len(frames)
    td = timed(lambda: pq.read_table(io.BytesIO(blob)), 2) / len(frames)
    rows.append(("parquet zstd-3 column", te, td, len(blob) / len(frames)))
    base = rows[-1][1]
    for name, te, td, size in rows:
        print(
            f"{name:24s} encode {te:6.2f} ms ({te / base:5.1f}x parquet)  decode {td:6.2f} ms  "
            f"{size / 1e3:7.1f} kB ({size / raw:.2f} of raw)"
        )


if __name__ == "__main__":
    main()
