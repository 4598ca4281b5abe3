"""`annotate run` and `annotate status`: the whole pipeline over many episodes.

The unit of work and of resume is the episode. ``process_episode`` runs ingest -> align -> graph -> cot
for one log, skipping every stage whose completion marker is current; the executors only decide where
that function runs:

- ``local``: a process pool (``concurrent.futures``, spawn context) of ``--workers`` processes;
- ``ray``: Ray tasks on an existing cluster (``--address``) or a local one on 127.0.0.1. Ray retries a
  task only when its worker dies (an infrastructure failure), ``max_retries`` times; an
  ``AnnotatorError`` is a result, never retried.

A failed episode is recorded (``W/status/<episode>.<stage>.failed.json`` and ``W/logs/``) and does not
stop the others; shards are then built from the complete episodes and the run exits non-zero.
"""

from __future__ import annotations

import concurrent.futures as cf
import io
import multiprocessing as mp
import os
import time
import traceback
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from annotator.config import PipelineConfig
from annotator.errors import AnnotatorError, ConfigError
from annotator.workdir import STAGES, Workdir, read_json

EXECUTORS = ("local", "ray")


@dataclass(frozen=True)
class RunOptions:
    logs: tuple[Path, ...]
    work: Path
    out: Path
    # "local" (process pool) or "ray".
    executor: str = "local"
    # Episodes processed at once.
    workers: int = 2
    # Ray cluster address; None starts a local cluster on 127.0.0.1.
    address: str | None = None
    # Build shards from the complete episodes even when some failed (the default); False: no shards then.
    include_failed: bool = True
    # Ray: retries of a task whose worker died.
    max_retries: int = 2


@dataclass(frozen=True)
class EpisodeOutcome:
    log: str
    episode: str
    # stage -> "done" | "skipped" | "failed"
    stages: dict[str, str]
    reason: str = ""
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        return not self.reason


@dataclass(frozen=True)
class RunResult:
    outcomes: tuple[EpisodeOutcome, ...]
    shard_summary: dict[str, Any] = field(default_factory=dict)
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        return all(o.ok for o in self.outcomes)

    def counts(self) -> dict[str, dict[str, int]]:
        """stage -> {"done": n, "skipped": n, "failed": n}: what this run actually did."""
        out: dict[str, dict[str, int]] = {s: {"done": 0, "skipped": 0, "failed": 0} for s in STAGES}
        for o in self.outcomes:
            for s, state in o.stages.items():
                out[s][state] += 1
        return out

    def render(self) -> str:
        lines = [f"run: {len(self.outcomes)} episodes in {self.seconds:.1f} s"]
        for s, c in self.counts().items():
            lines.append(f"  {s:7s} done {c['done']:4d}  skipped (current) {c['skipped']:4d}  failed {c['failed']:4d}")
        for o in self.outcomes:
            if not o.ok:
                lines.append(f"  FAILED {o.episode}: {o.reason}")
        if self.shard_summary:
            lines.append("  shards: " + " ".join(f"{k}={v}" for k, v in self.shard_summary.items()
                                                   if isinstance(v, int | float | str)))
        return "\n".join(lines)


def episode_id(log: Path) -> str:
    """The episode id of a log: its file (or bag folder) name without the suffix."""
    from annotator.stages.ingest import episode_id as _episode_id

    return _episode_id(Path(log))


def _write_log(work: Workdir, episode: str, stage: str, text: str) -> None:
    work.logs_dir.mkdir(parents=True, exist_ok=True)
    (work.logs_dir / f"{episode}.{stage}.log").write_text(text, encoding="utf-8")


def process_episode(log: Path, cfg: PipelineConfig, work_root: Path) -> EpisodeOutcome:
    """Ingest, align, graph and cot for one log; the same function for every executor."""
    from annotator.stages.ingest import ingest_logs
    from annotator.stages.runner import EPISODE_STAGES, run_stage

    t0 = time.perf_counter()
    work = Workdir(work_root)
    episode = episode_id(log)
    stages: dict[str, str] = {}
    stage = "ingest"
    try:
        already = work.done_record(episode, "ingest") is not None
        results = list(ingest_logs([log], cfg, work))
        stages["ingest"] = "skipped" if already and all(st.get("skipped") for _, st in results) else "done"
        _write_log(work, episode, "ingest", f"{log}: {results}\n")
        for ep, _stats in results:
            for stage in EPISODE_STAGES:
                res = run_stage(stage, ep, cfg, work)
                stages[stage] = "skipped" if res.skipped else "done"
                _write_log(work, ep, stage, f"{'skipped (current)' if res.skipped else 'done'}: {res.stats}\n")
    except AnnotatorError as err:
        stages[stage] = "failed"
        work.mark_failed(episode, stage, str(err))
        _write_log(work, episode, stage, f"error: {err}\n")
        return EpisodeOutcome(str(log), episode, stages, str(err), time.perf_counter() - t0)
    except Exception as err:  # a bug: keep the traceback in the log, the one line in the status
        buf = io.StringIO()
        traceback.print_exc(file=buf)
        stages[stage] = "failed"
        reason = f"internal error in stage {stage}: {type(err).__name__}: {err} (see {work.logs_dir}/{episode}.{stage}.log)"
        work.mark_failed(episode, stage, reason)
        _write_log(work, episode, stage, buf.getvalue())
        return EpisodeOutcome(str(log), episode, stages, reason, time.perf_counter() - t0)
    return EpisodeOutcome(str(log), episode, stages, "", time.perf_counter() - t0)


# ----------------------------------------------------------------------------------- executors


def _run_local(logs: list[Path], cfg: PipelineConfig, opts: RunOptions, on_done: Callable[[EpisodeOutcome], None]) -> None:
    if opts.workers <= 1:
        for log in logs:
            on_done(process_episode(log, cfg, opts.work))
        return
    ctx = mp.get_context("spawn")
    with cf.ProcessPoolExecutor(max_workers=opts.workers, mp_context=ctx) as pool:
        futures = [pool.submit(process_episode, log, cfg, opts.work) for log in logs]
        for fut in cf.as_completed(futures):
            on_done(fut.result())


def ray_init(address: str | None) -> Any:
    """Connect to a cluster at ``address`` or start a small local one on 127.0.0.1."""
    try:
        import ray
    except ImportError as err:
        from annotator.errors import MissingExtraError

        raise MissingExtraError("ray", "ray", "--executor ray") from err
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    os.environ.setdefault("RAY_AUTH_MODE", "disabled")
    if not ray.is_initialized():
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(include_dashboard=False, log_to_driver=False, object_store_memory=200 * 1024 * 1024,
                     _node_ip_address="127.0.0.1")
    return ray


def _run_ray(logs: list[Path], cfg: PipelineConfig, opts: RunOptions, on_done: Callable[[EpisodeOutcome], None]) -> None:
    ray = ray_init(opts.address)
    # Only a dead worker (infrastructure) is retried; an exception raised by the stage is a result.
    remote = ray.remote(num_cpus=1, max_retries=opts.max_retries, retry_exceptions=False)(process_episode)
    pending = [remote.remote(log, cfg, opts.work) for log in logs]
    started_here = not opts.address
    try:
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                on_done(ray.get(ref))
    finally:
        if started_here:
            ray.shutdown()


def run_pipeline(opts: RunOptions, cfg: PipelineConfig) -> RunResult:
    """Run every log through the episode stages on the chosen executor, then shard."""
    from annotator.progress import progress

    if opts.executor not in EXECUTORS:
        raise ConfigError(f"--executor: expected one of {', '.join(EXECUTORS)}, got '{opts.executor}'")
    if opts.workers < 1:
        raise ConfigError(f"--workers: must be at least 1, got {opts.workers}")
    t0 = time.perf_counter()
    work = Workdir(opts.work)
    work.save_pipeline(cfg)
    logs = sorted({Path(p).resolve() for p in opts.logs})
    ids = [episode_id(p) for p in logs]
    dup = {i for i in ids if ids.count(i) > 1}
    if dup:
        raise ConfigError(f"two logs map to the same episode id '{sorted(dup)[0]}'; rename one of them")
    outcomes: list[EpisodeOutcome] = []
    bar = progress(range(len(logs)), desc="episodes", unit="episode")
    it = iter(bar)

    def on_done(outcome: EpisodeOutcome) -> None:
        outcomes.append(outcome)
        next(it, None)

    if opts.executor == "local":
        _run_local(logs, cfg, opts, on_done)
    else:
        _run_ray(logs, cfg, opts, on_done)
    for _ in it:  # close the bar
        pass
    outcomes.sort(key=lambda o: o.episode)
    complete = [o.episode for o in outcomes if o.ok]
    summary: dict[str, Any] = {}
    if complete and (opts.include_failed or len(complete) == len(outcomes)):
        from annotator.stages.shard import build_shards

        summary = build_shards(work, cfg, complete, opts.out)
    return RunResult(tuple(outcomes), summary, time.perf_counter() - t0)


# ----------------------------------------------------------------------------------- status


@dataclass(frozen=True)
class StatusReport:
    work: Path
    # episode -> stage -> "done" | "stale" | "failed" | "pending"
    table: dict[str, dict[str, str]]
    failures: dict[tuple[str, str], str]

    def render(self) -> str:
        lines = [f"work folder {self.work}: {len(self.table)} episodes"]
        header = f"  {'episode':40s} " + " ".join(f"{s:8s}" for s in STAGES)
        lines.append(header)
        for ep, row in sorted(self.table.items()):
            lines.append(f"  {ep:40s} " + " ".join(f"{row.get(s, 'pending'):8s}" for s in STAGES))
        totals: dict[str, int] = {}
        for row in self.table.values():
            for s in STAGES:
                totals[row.get(s, "pending")] = totals.get(row.get(s, "pending"), 0) + 1
        lines.append("  totals: " + ", ".join(f"{k} {v}" for k, v in sorted(totals.items())))
        for (ep, stage), reason in sorted(self.failures.items()):
            lines.append(f"  FAILED {ep} [{stage}]: {reason} (log: {self.work / 'logs' / f'{ep}.{stage}.log'})")
        return "\n".join(lines)


def _episode_names(work: Workdir) -> Iterable[str]:
    names = set()
    if work.episodes_dir.is_dir():
        names |= {p.name for p in work.episodes_dir.iterdir() if p.is_dir()}
    if work.status_dir.is_dir():
        names |= {p.name.rsplit(".", 3)[0] for p in work.status_dir.glob("*.failed.json")}
    return sorted(names)


def status_report(work_root: Path) -> StatusReport:
    """What is done, stale (done with another config or input), failed or pending, per episode."""
    from annotator.stages.runner import EPISODE_STAGES, stage_hashes

    work = Workdir(work_root)
    cfg = work.load_pipeline()
    table: dict[str, dict[str, str]] = {}
    failures: dict[tuple[str, str], str] = {}
    for ep in _episode_names(work):
        row: dict[str, str] = {}
        for stage in STAGES:
            failed = work.status_dir / f"{ep}.{stage}.failed.json"
            rec = work.done_record(ep, stage)
            if failed.is_file():
                row[stage] = "failed"
                failures[(ep, stage)] = str(read_json(failed).get("reason", "?"))
            elif rec is None:
                row[stage] = "pending"
            elif stage in EPISODE_STAGES:
                try:
                    ch, ih = stage_hashes(stage, ep, cfg, work)
                    row[stage] = "done" if work.is_current(ep, stage, ch, ih) else "stale"
                except AnnotatorError:
                    row[stage] = "stale"
            else:
                row[stage] = "done"
        table[ep] = row
    return StatusReport(Path(work_root), table, failures)
