"""`annotate run` throughput: episodes per minute (local and Ray, 1 and 2 workers), the end-to-end time
against the least work any converter must do, and the real-time factor.

The least work: one bare read of every log with mcap's reader plus one write of the payload bytes to
Parquet with the shards' codec (zstd, level [shard] zstd_level), in two variants: every topic of the log,
and only what the shards carry (the configured cameras' colour and depth topics and the joint state and
command streams; not the simulator-only segmentation and truth topics); the ratios are against the latter. Everything is measured side by side
in one run, on the same simulated episodes; each executor row starts from an empty work folder (a Ray
row includes starting and stopping its local cluster). Where the time goes: the per-stage wall seconds
of the 1-worker local run, summed over the episodes.

    .venv/bin/python benchmarks/bench_run.py [--episodes 3] [--seconds 6] [--resolution 640x480]
        [--executors local:1,local:2,ray:1,ray:2 | --no-ray] [--logs DIR (reuse simulated logs)] [--no-parts]

Also printed (unless --no-parts): ingest + shard alone, sequential in one process, for the payload path
(colour and non-graph depth read from the log by the shard stage) and the copying path it replaced, both
against the least work; the graph stage (another issue) is not in these two rows.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
os.environ.setdefault("RAY_AUTH_MODE", "disabled")

ROOT = Path(__file__).resolve().parent.parent
PIPELINE = ROOT / "pipelines" / "sim_food_preparation.toml"


def shard_topics(cfg) -> set[str]:  # type: ignore[no-untyped-def]
    """The log topics whose payload ends up in the shards: the cameras' colour and depth, the joint streams."""
    topics = {cfg.streams.joint_state, cfg.streams.joint_command}
    for cam in cfg.cameras.values():
        topics |= {cam.rgb, cam.depth}
    return {t for t in topics if t}


def least_work(logs: list[Path], out: Path, zstd_level: int, topics: set[str] | None = None) -> float:
    """Seconds for one bare read of the logs plus one zstd Parquet write of their payload bytes (of the
    messages on ``topics``; None: every message)."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    from mcap.reader import make_reader

    t0 = time.perf_counter()
    for i, log in enumerate(logs):
        names, times, payloads = [], [], []
        with open(log, "rb") as fh:
            for _schema, channel, message in make_reader(fh).iter_messages(
                topics=sorted(topics) if topics is not None else None
            ):
                names.append(channel.topic)
                times.append(message.log_time)
                payloads.append(message.data)
        table = pa.table(
            {
                "topic": names,
                "log_time_ns": pa.array(times, pa.int64()),
                "data": pa.array(payloads, pa.binary()),
            }
        )
        pq.write_table(  # the shards' options for payloads: no dictionary, no statistics
            table,
            out / f"least_{i}.parquet",
            compression="zstd",
            compression_level=zstd_level,
            row_group_size=64,
            use_dictionary=["topic"],
            write_statistics=["log_time_ns"],
        )
    return time.perf_counter() - t0


def ingest_and_shard(logs: list[Path], tmp: Path, copying: bool) -> tuple[float, float]:
    """(ingest seconds, shard seconds), sequential in this process: each log ingested (timed), its
    align/graph/cot run (not timed), then one shard build over all the episodes (timed). ``copying``:
    ingest stores every payload and the shard stage copies them (the path before issue #17); else
    the colour and non-graph depth payloads stay in the log and the shard stage reads them from it."""
    import contextlib
    import io

    from annotator.config import load_pipeline
    from annotator.shards.builder import build_shards
    from annotator.stages import ingest
    from annotator.stages.runner import EPISODE_STAGES, run_stage
    from annotator.workdir import Workdir

    cfg = load_pipeline(PIPELINE)
    root = tmp / f"part_{'copy' if copying else 'log'}"
    shutil.rmtree(root, ignore_errors=True)
    work = Workdir(root / "work")
    policy = ingest.payload_policy
    if copying:
        ingest.payload_policy = lambda cfg, stream: (True, False)  # type: ignore[assignment]
    t_ingest, episodes = 0.0, []
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            for log in logs:
                t0 = time.perf_counter()
                ((ep, _),) = list(ingest.ingest_logs([log], cfg, work))
                t_ingest += time.perf_counter() - t0
                for s in EPISODE_STAGES:
                    run_stage(s, ep, cfg, work)
                episodes.append(ep)
    finally:
        ingest.payload_policy = policy  # type: ignore[assignment]
    t0 = time.perf_counter()
    build_shards(work, cfg, episodes, root / "shards")
    return t_ingest, time.perf_counter() - t0


def timed_run(logs: list[Path], tmp: Path, executor: str, workers: int):  # type: ignore[no-untyped-def]
    from annotator.config import load_pipeline
    from annotator.driver import RunOptions, run_pipeline

    work, out = tmp / f"work_{executor}_{workers}", tmp / f"shards_{executor}_{workers}"
    shutil.rmtree(work, ignore_errors=True)
    shutil.rmtree(out, ignore_errors=True)
    cfg = load_pipeline(PIPELINE)
    t0 = time.perf_counter()
    res = run_pipeline(
        RunOptions(logs=tuple(logs), work=work, out=out, executor=executor, workers=workers), cfg
    )
    dt = time.perf_counter() - t0
    if not res.ok:
        print(res.render(), file=sys.stderr)
        raise SystemExit(1)
    return dt, res


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--resolution", default="640x480")
    ap.add_argument("--executors", default="local:1,local:2,ray:1,ray:2")
    ap.add_argument("--no-ray", action="store_true", help="drop the ray rows of --executors")
    ap.add_argument("--logs", type=Path, default=None, help="a folder for the simulated logs (kept, reused)")
    ap.add_argument("--no-parts", action="store_true", help="skip the ingest + shard measurement")
    args = ap.parse_args()

    from _common import simulate

    from annotator.config import load_pipeline

    tmp = Path(tempfile.mkdtemp(prefix="bench_run_"))
    try:
        logs_dir = args.logs or tmp / "logs"
        key = f"{args.episodes}x{args.seconds:g}s_{args.resolution}"
        logs = sorted((logs_dir / key).glob("*.mcap"))
        if len(logs) != args.episodes:
            t0 = time.perf_counter()
            logs = simulate(logs_dir / key, seconds=args.seconds, resolution=args.resolution, episodes=args.episodes)
            print(f"simulated {args.episodes} episodes in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
        sim_seconds = args.episodes * args.seconds
        cfg = load_pipeline(PIPELINE)
        base_all = least_work(logs, tmp, cfg.shard.zstd_level)
        base = least_work(logs, tmp, cfg.shard.zstd_level, shard_topics(cfg))
        parts = {} if args.no_parts else {
            "payloads from the log": ingest_and_shard(logs, tmp, copying=False),
            "copying path (before #17)": ingest_and_shard(logs, tmp, copying=True),
        }
        rows, stage_secs = [], {}
        specs = [spec.split(":") for spec in args.executors.split(",")]
        if args.no_ray:
            specs = [s for s in specs if s[0] != "ray"]
        ray_start = None
        if any(ex == "ray" for ex, _ in specs):  # one warm local cluster for every Ray row, timed apart
            from annotator.driver import ray_init

            t0 = time.perf_counter()
            ray = ray_init(None, num_cpus=max(int(w) for ex, w in specs if ex == "ray"))
            ray_start = time.perf_counter() - t0
        for ex, w in specs:
            dt, res = timed_run(logs, tmp, ex, int(w))
            rows.append((ex, int(w), dt, args.episodes / dt * 60.0, dt / base, sim_seconds / dt))
            if not stage_secs:
                for o in res.outcomes:
                    for s, v in o.stage_seconds.items():
                        stage_secs[s] = stage_secs.get(s, 0.0) + v
                # the shards are written while the episodes run; this is what is left after the last one
                stage_secs["shard (after the last episode)"] = (
                    res.seconds - sum(o.seconds for o in res.outcomes) if int(w) == 1 else 0
                )
        mb = sum(p.stat().st_size for p in logs) / 1e6
        print(
            f"{args.episodes} episodes x {args.seconds:g} s ({mb:.0f} MB of MCAP), three {args.resolution} RGB-D "
            f"cameras at 30 Hz + 150 Hz streams; {os.cpu_count()} CPUs"
        )
        print(f"least work (bare mcap read + zstd Parquet write of the payload), every topic: {base_all:.2f} s")
        print(
            f"least work, only the topics the shards carry (rgb + depth of {len(cfg.cameras)} cameras, joint "
            f"streams): {base:.2f} s  <- 'vs least work' below"
        )
        print(
            f"{'executor':8s} {'workers':>7s} {'seconds':>8s} {'episodes/min':>13s} {'vs least work':>14s} "
            f"{'x real time':>12s}"
        )
        for ex, w, dt, epm, ratio, rt in rows:
            print(f"{ex:8s} {w:7d} {dt:8.2f} {epm:13.2f} {ratio:13.2f}x {rt:11.2f}x")
        for name, (t_in, t_sh) in parts.items():
            print(
                f"ingest + shard only ({name}; sequential, one process, graph/align/cot not counted): "
                f"ingest {t_in:.2f} s + shard {t_sh:.2f} s = {t_in + t_sh:.2f} s = {(t_in + t_sh) / base:.2f}x least work"
            )
        if stage_secs:
            total = sum(stage_secs.values())
            print(
                f"where the time goes ({rows[0][0]}:{rows[0][1]}, summed over episodes): "
                + ", ".join(f"{s} {v:.1f} s ({100 * v / total:.0f}%)" for s, v in stage_secs.items())
            )
        if ray_start is not None:
            print(
                f"ray rows: on one local cluster started beforehand ({ray_start:.1f} s to start, not in the rows; "
                "`annotate run --executor ray` without --address pays it, plus ~1.5 s to stop)"
            )
            ray.shutdown()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
