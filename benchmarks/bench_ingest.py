"""Ingest: its time against a bare read of the same MCAP, and its peak memory against the log's length.

    .venv/bin/python benchmarks/bench_ingest.py [--seconds 6] [--resolution 320x240] [--short-min 1 --long-min 10]

1. One simulated episode (annotator.sim.generate): wall time of `ingest_logs` (fresh work folder) vs
   a bare `mcap` read of every message record of the same file (no decoding), and vs our source's
   decoded read (`open_log(...).messages()`), all in this run: the ratios are what to look at.
2. Peak RSS of `ingest_logs` in a fresh subprocess for a short and a long synthetic log (one 30 Hz
   JPEG + 16UC1 depth camera with CameraInfo, 150 Hz joint states and commands): VmHWM after ingest
   minus VmRSS before it (the peak is reset through /proc/self/clear_refs after the imports). It must
   not grow with the log's length.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")

PIPELINE = """
name = "bench"
[robot]
urdf = "{urdf}"
base_frame = "base_link"
joints = ["j0", "j1", "j2", "j3", "j4", "j5", "j6", "j7"]
end_effectors = ["left_tcp"]
[cameras.head]
rgb = "/head/color/image_raw/compressed"
depth = "/head/depth/image_raw"
info = "/head/color/camera_info"
frame = "head_camera_optical_frame"
[streams]
joint_state = "/joint_states"
joint_command = "/joint_commands"
"""

CHILD = """
import sys, time
from pathlib import Path
from annotator.config import load_pipeline
from annotator.stages.ingest import ingest_logs
from annotator.workdir import Workdir
import pyarrow as pa, pyarrow.parquet, mcap.reader, rosbags.typesys
from annotator.sources import open_log

def status(key):
    for line in open("/proc/self/status"):
        if line.startswith(key):
            return int(line.split()[1])

pa.array([0])  # pyarrow imports pandas on first use: part of the baseline
cfg = load_pipeline(sys.argv[2])
before = status("VmRSS:")
with open("/proc/self/clear_refs", "w") as fh:  # reset the peak (VmHWM) to the current RSS
    fh.write("5")
t = time.perf_counter()
list(ingest_logs([Path(sys.argv[1])], cfg, Workdir(Path(sys.argv[3]))))
print("seconds", time.perf_counter() - t)
print("rss_before_kb", before)
print("peak_kb", status("VmHWM:"))
"""


def synthetic_log(path: Path, minutes: float, width: int = 160, height: int = 120) -> int:
    """A log of realistic rates: 30 Hz JPEG + depth + CameraInfo, 150 Hz joint states and commands."""
    import cv2
    import numpy as np

    from annotator import rosmsg
    from annotator.sim.writers import open_log_writer

    rng = np.random.default_rng(0)
    jpegs = []
    depths = []
    for i in range(8):  # a few distinct frames, cycled (encoding is not what is measured)
        yy, xx = np.mgrid[0:height, 0:width]
        img = np.stack([(xx * 3 + i * 20) % 256, (yy * 2) % 256, (xx + yy + i) % 256], -1).astype(np.uint8)
        ok, buf = cv2.imencode(".jpg", img + rng.integers(0, 20, img.shape, dtype=np.uint8))
        assert ok
        jpegs.append(bytes(buf))
        depths.append((800 + 3 * xx + 2 * yy + 10 * i).astype(np.uint16))
    K = np.array([[100.0, 0, width / 2], [0, 100.0, height / 2], [0, 0, 1]])
    names = [f"j{i}" for i in range(8)]
    t0 = 1_700_000_000_000_000_000
    n_ticks = int(minutes * 60 * 150)
    with open_log_writer(path, "mcap") as log:
        for k in range(n_ticks):
            t = t0 + k * 6_666_667
            q = np.sin(k / 150 + np.arange(8))
            log.write(
                "/joint_states",
                "sensor_msgs/msg/JointState",
                t + 500_000,
                rosmsg.joint_state(t, names, q, q, q),
            )
            log.write(
                "/joint_commands", "sensor_msgs/msg/JointState", t + 400_000, rosmsg.joint_state(t, names, q)
            )
            if k % 5 == 0:
                i = (k // 5) % len(jpegs)
                fr = "head_camera_optical_frame"
                log.write(
                    "/head/color/image_raw/compressed",
                    "sensor_msgs/msg/CompressedImage",
                    t + 9_000_000,
                    rosmsg.compressed_image(t, fr, "jpeg", jpegs[i]),
                )
                log.write(
                    "/head/depth/image_raw",
                    "sensor_msgs/msg/Image",
                    t + 9_100_000,
                    rosmsg.image(t, fr, "16UC1", depths[i]),
                )
                log.write(
                    "/head/color/camera_info",
                    "sensor_msgs/msg/CameraInfo",
                    t + 9_200_000,
                    rosmsg.camera_info(t, fr, width, height, K),
                )
    return path.stat().st_size


def bare_read(path: Path) -> tuple[int, int]:
    from mcap.reader import make_reader

    n = size = 0
    with open(path, "rb") as fh:
        for _schema, _channel, message in make_reader(fh).iter_messages(log_time_order=True):
            n += 1
            size += len(message.data)
    return n, size


def decoded_read(path: Path) -> int:
    from annotator.sources import open_log

    with open_log(path) as log:
        return sum(1 for _ in log.messages())


def child(log: Path, toml: Path, work: Path) -> dict[str, float]:
    out = subprocess.run(
        [sys.executable, "-c", CHILD, str(log), str(toml), str(work)],
        check=True,
        capture_output=True,
        text=True,
        cwd=ROOT,
    ).stdout
    return {k: float(v) for k, v in (line.split() for line in out.splitlines() if line.strip())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=6.0, help="simulated episode length")
    ap.add_argument("--resolution", default="320x240")
    ap.add_argument("--short-min", type=float, default=1.0)
    ap.add_argument("--long-min", type=float, default=10.0)
    ap.add_argument("--skip-sim", action="store_true", help="only the memory part")
    ap.add_argument("--skip-memory", action="store_true", help="only the timing part")
    args = ap.parse_args()

    from annotator.config import load_pipeline
    from annotator.stages.ingest import ingest_logs
    from annotator.workdir import Workdir

    with tempfile.TemporaryDirectory(prefix="bench_ingest_") as tmpdir:
        tmp = Path(tmpdir)
        results: dict[str, object] = {}
        if not args.skip_sim:
            from _common import simulate

            t = time.perf_counter()
            (log,) = simulate(tmp / "sim", seconds=args.seconds, resolution=args.resolution)
            print(
                f"simulated {log.name}: {log.stat().st_size / 1e6:.1f} MB in {time.perf_counter() - t:.1f} s"
            )
            cfg = load_pipeline(ROOT / "pipelines" / "sim_food_preparation.toml")
            import pyarrow as pa

            t = time.perf_counter()
            pa.array([0])  # pyarrow imports pandas on first use: a one-off per process, kept out of the ratio
            print(f"pyarrow first use (imports pandas): {time.perf_counter() - t:.2f} s, once per process")
            bare_read(log)  # warm the page cache for everyone
            t = time.perf_counter()
            n, size = bare_read(log)
            t_bare = time.perf_counter() - t
            t = time.perf_counter()
            decoded_read(log)
            t_dec = time.perf_counter() - t
            t = time.perf_counter()
            ((_ep, stats),) = ingest_logs([log], cfg, Workdir(tmp / "work"))
            t_ing = time.perf_counter() - t
            print(f"bare mcap read : {t_bare:7.3f} s  ({n} messages, {size / 1e6:.1f} MB payload)")
            print(f"decoded read   : {t_dec:7.3f} s  ({t_dec / t_bare:5.1f}x bare)")
            print(
                f"ingest         : {t_ing:7.3f} s  ({t_ing / t_bare:5.1f}x bare, {t_ing / t_dec:4.2f}x decoded; "
                f"{args.seconds / t_ing:.1f}x real time)"
            )
            results["sim"] = {
                "bare_s": t_bare,
                "decoded_s": t_dec,
                "ingest_s": t_ing,
                "messages": n,
                "ingest_over_bare": t_ing / t_bare,
                "stats_messages": stats["messages"],
            }

        if args.skip_memory:
            print(json.dumps(results, indent=1, default=str))
            return
        toml = tmp / "bench.toml"
        toml.write_text(
            PIPELINE.format(urdf=ROOT / "sample_data" / "robots" / "bimanual_panda" / "bimanual_panda.urdf")
        )
        mem = {}
        for label, minutes in (("short", args.short_min), ("long", args.long_min)):
            log = tmp / f"synthetic_{label}.mcap"
            t = time.perf_counter()
            size = synthetic_log(log, minutes)
            t_write = time.perf_counter() - t
            r = child(log, toml, tmp / f"w_{label}")
            mem[label] = (r["peak_kb"] - r["rss_before_kb"]) / 1024
            print(
                f"{minutes:5.1f} min log: {size / 1e6:7.1f} MB (written in {t_write:.1f} s), ingest "
                f"{r['seconds']:.1f} s, peak RSS above imports {mem[label]:.1f} MiB"
            )
            log.unlink()
        ratio = mem["long"] / max(mem["short"], 1e-6)
        print(f"peak memory long/short: {ratio:.2f} (log length ratio {args.long_min / args.short_min:.0f})")
        results["memory_mib"] = mem
        results["memory_ratio"] = ratio
        print(json.dumps(results, indent=1, default=str))


if __name__ == "__main__":
    main()
