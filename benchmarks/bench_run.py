"""`annotate run` throughput: episodes per minute (local and Ray, 1 and 2 workers), the end-to-end time
against the least work any converter must do, and the real-time factor.

The least work: one bare read of every log with mcap's reader plus one write of the payload bytes to
Parquet with the shards' codec (zstd, level [shard] zstd_level) of what the shards carry (the configured
cameras' colour and depth topics and the joint state and command streams; not the simulator-only
segmentation and truth topics; --every-topic: also of every topic). Everything is measured side by side on
the same simulated episodes, in --repeat rounds: each round times the least work, then every executor row
(each from an empty work folder; the Ray rows on one local cluster started beforehand), then the ingest +
shard rows; ratios are taken within a round and the medians over the rounds printed, with the CPU seconds
(user + system, this process and its finished children) of the local rows, which a busy shared machine
disturbs less than wall time. Where the time goes: the per-stage wall seconds of the first local:1 run.

    .venv/bin/python benchmarks/bench_run.py [--episodes 3] [--seconds 6] [--resolution 640x480]
        [--executors local:1,local:2,ray:1,ray:2 | --no-ray] [--logs DIR (reuse simulated logs)] [--no-parts]
        [--repeat N] [--every-topic]

Also printed (unless --no-parts): ingest + shard alone, sequential in one process, for the payload path
(colour and non-graph depth read from the log by the shard stage) and the copying path it replaced, both
against the least work; the graph stage (another issue) is not in these two rows.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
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


def cpu_seconds() -> float:
    """User + system CPU seconds of this process and of its children that have finished."""
    import resource

    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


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
    ap.add_argument("--repeat", type=int, default=1, help="rounds (medians are printed)")
    ap.add_argument("--every-topic", action="store_true", help="also time the least work over every topic")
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
        specs = [spec.split(":") for spec in args.executors.split(",")]
        if args.no_ray:
            specs = [s for s in specs if s[0] != "ray"]
        ray_start = None
        if any(ex == "ray" for ex, _ in specs):  # one warm local cluster for every Ray row, timed apart
            from annotator.driver import ray_init

            t0 = time.perf_counter()
            ray = ray_init(None, num_cpus=max(int(w) for ex, w in specs if ex == "ray"))
            ray_start = time.perf_counter() - t0
        # Rounds: in each, the least work, every executor row and the ingest + shard rows, one after the
        # other; ratios are taken within a round (side by side), then the medians over the rounds.
        wall: dict[str, list[float]] = {}
        cpu: dict[str, list[float]] = {}
        ratio: dict[str, list[float]] = {}
        cpu_ratio: dict[str, list[float]] = {}
        stage_secs: dict[str, float] = {}
        base_all = least_work(logs, tmp, cfg.shard.zstd_level) if args.every_topic else None
        for _round in range(args.repeat):
            measured: dict[str, tuple[float, float]] = {}
            c0 = cpu_seconds()
            t_base = least_work(logs, tmp, cfg.shard.zstd_level, shard_topics(cfg))
            measured["least work"] = (t_base, cpu_seconds() - c0)
            for ex, w in specs:
                c0 = cpu_seconds()
                dt, res = timed_run(logs, tmp, ex, int(w))
                measured[f"{ex}:{w}"] = (dt, cpu_seconds() - c0 if ex == "local" else float("nan"))
                if not stage_secs and ex == "local" and int(w) == 1:
                    for o in res.outcomes:
                        for st, v in o.stage_seconds.items():
                            stage_secs[st] = stage_secs.get(st, 0.0) + v
                    # the shards are written while the episodes run; this is what is left after the last one
                    stage_secs["shard (after the last episode)"] = res.seconds - sum(o.seconds for o in res.outcomes)
            if not args.no_parts:
                for name, copying in (("ingest + shard (payloads from the log)", False),
                                      ("ingest + shard (copying path, before #17)", True)):
                    t_in, t_sh = ingest_and_shard(logs, tmp, copying=copying)
                    measured[name] = (t_in + t_sh, float("nan"))
            for k, (dt, c) in measured.items():
                wall.setdefault(k, []).append(dt)
                cpu.setdefault(k, []).append(c)
                ratio.setdefault(k, []).append(dt / t_base)
                cpu_ratio.setdefault(k, []).append(c / measured["least work"][1])
        mb = sum(p.stat().st_size for p in logs) / 1e6
        med = statistics.median
        print(
            f"{args.episodes} episodes x {args.seconds:g} s ({mb:.0f} MB of MCAP), three {args.resolution} RGB-D "
            f"cameras at 30 Hz + 150 Hz streams; {os.cpu_count()} CPUs; medians of {args.repeat} rounds"
        )
        if base_all is not None:
            print(f"least work (bare mcap read + zstd Parquet write of the payload), every topic: {base_all:.2f} s")
        print(
            f"least work = bare mcap read + zstd Parquet write of the topics the shards carry (rgb + depth of "
            f"{len(cfg.cameras)} cameras, joint streams): {med(wall['least work']):.2f} s"
        )
        print(
            f"{'row':44s} {'seconds':>8s} {'vs least work':>14s} {'CPU s':>7s} {'CPU vs least':>13s} "
            f"{'episodes/min':>13s} {'x real time':>12s}"
        )
        for k in wall:
            dt = med(wall[k])
            c = med(cpu[k]) if not any(v != v for v in cpu[k]) else float("nan")
            cr = med(cpu_ratio[k]) if c == c else float("nan")
            print(f"{k:44s} {dt:8.2f} {med(ratio[k]):13.2f}x {c:7.1f} {cr:12.2f}x "
                  f"{args.episodes / dt * 60.0:13.2f} {sim_seconds / dt:11.2f}x")
        print("  (ingest + shard rows: sequential in one process; the graph, align and cot stages not counted; "
              "CPU s: user + system of this process and its finished children, local rows only)")
        if stage_secs:
            total = sum(stage_secs.values())
            print(
                "where the time goes (local:1, first round, summed over episodes): "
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
