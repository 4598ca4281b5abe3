"""The pipeline driver (`annotate run`): the whole pipeline over many episodes.

The unit of work and of resume is the episode. ``process_episode`` runs ingest -> align -> graph -> cot
for one log, skipping every stage whose completion marker is current; the executors only decide where
that function runs:

- ``local``: a process pool (``concurrent.futures``, spawn context) of ``--workers`` processes
  (``--workers 1``: in the calling process);
- ``ray``: Ray tasks on an existing cluster (``--address``) or a local one on 127.0.0.1 with
  ``--workers`` CPUs. At most ``--workers`` episodes are in flight. Ray retries a task only when its
  worker dies (an infrastructure failure), ``max_retries`` times; an ``AnnotatorError`` (or a bug) in a
  stage is a result, never retried. An episode whose worker died more often than that is recorded as
  failed. The work folder must be on storage every node sees (paths are made absolute).

A failed episode is recorded (``W/status/<episode>.<stage>.failed.json`` with the one-line reason,
``W/logs/<episode>.<stage>.log`` with what the stage printed and, for a bug, the traceback) and does not
stop the others; shards are then built from the complete episodes (``include_failed=False``: no shards)
and the run exits non-zero. The shards are written while the episodes run (``_ShardFeed``): each
complete episode is appended, in episode order, as soon as every episode before it has finished.

One progress bar counts episode-stages (and the shard build) over the whole run; it advances as the
stage logs appear in the work folder, so it works the same for both executors.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import dataclasses
import io
import multiprocessing as mp
import os
import signal
import threading
import time
import traceback
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args

from annotator.config import PipelineConfig
from annotator.episode_plan import EpisodePlan, episode_id, plan_episodes
from annotator.errors import (
    AnnotatorError,
    ConfigError,
    Interrupted,
    MissingExtraError,
    WorkdirError,
    storage_error,
)
from annotator.processes import Stop, run_task, stop_on_signals, terminate_pool, worker_init
from annotator.workdir import STAGES, Workdir, check_folder, remove_stale_temporaries

Executor = Literal["local", "ray"]
EXECUTORS: tuple[Executor, ...] = get_args(Executor)
# Seconds between looks at the work folder for the progress bar.
POLL_S = 0.5
# Ray: the object store of a local cluster (it holds only configs and small outcomes).
RAY_OBJECT_STORE_BYTES = 200 * 1024 * 1024


@dataclass(frozen=True)
class RunOptions:
    """What ``annotate run`` was asked to do; checked when made (like ``view.ViewOptions``)."""

    # The logs: MCAP files, ROS 1 bags or ROS 2 bag folders (each one or more episodes, [episodes]).
    logs: tuple[Path, ...]
    # The work folder (shared storage for a multi-node Ray cluster).
    work: Path
    # The shard folder to write.
    out: Path
    # "local" (process pool) or "ray".
    executor: Executor = "local"
    # Episodes processed at once.
    workers: int = 2
    # Ray cluster address; None starts a local cluster on 127.0.0.1.
    address: str | None = None
    # Build shards from the complete episodes even when some failed (the default); False: no shards then.
    include_failed: bool = True
    # Ray: retries of a task whose worker died.
    max_retries: int = 2

    def __post_init__(self) -> None:
        if self.executor not in EXECUTORS:
            raise ConfigError(f"--executor: expected one of {', '.join(EXECUTORS)}, got '{self.executor}'")
        if self.workers < 1:
            raise ConfigError(f"--workers: must be at least 1, got {self.workers}")
        if self.max_retries < 0:
            raise ConfigError(f"max_retries: must be at least 0, got {self.max_retries}")


@dataclass(frozen=True)
class EpisodeOutcome:
    log: str
    episode: str
    # stage -> "done" | "skipped" | "failed"
    stages: dict[str, str]
    reason: str = ""
    seconds: float = 0.0
    # stage -> wall seconds spent in it (skipped stages: the time to check the marker)
    stage_seconds: dict[str, float] = field(default_factory=dict)
    # The failure is a bug in the annotator (its traceback is in the stage's log), not bad input.
    bug: bool = False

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

    @property
    def exit_code(self) -> int:
        """0: every episode complete; 1: an episode failed on a bug; 2: episodes failed on their input."""
        if any(o.bug for o in self.outcomes):
            return 1
        return 0 if self.ok else 2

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
            lines.append(
                f"  {s:7s} done {c['done']:4d}  skipped (current) {c['skipped']:4d}  failed {c['failed']:4d}"
            )
        for o in self.outcomes:
            if not o.ok:
                lines.append(f"  FAILED {o.episode}: {o.reason}")
        if self.shard_summary:
            lines.append(
                "  shards: "
                + " ".join(
                    f"{k}={v}" for k, v in self.shard_summary.items() if isinstance(v, int | float | str)
                )
            )
        elif self.outcomes and not self.ok:
            lines.append("  shards: none written")
        return "\n".join(lines)


def _plan(unit: EpisodePlan | Path) -> EpisodePlan:
    """The episode a worker is given: a plan, or a log taken whole (one episode named after it)."""
    return unit if isinstance(unit, EpisodePlan) else EpisodePlan(Path(unit), episode_id(Path(unit)))


@contextlib.contextmanager
def _captured() -> Iterator[io.StringIO]:
    """What a stage prints goes to its log, not to the terminal of the run."""
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(buf):
        yield buf


_WARM: list[threading.Thread] = []


def warm_graph_imports() -> None:
    """Import torch and pytorch-kinematics (the graph stage's ~2.5 s) on a background thread, once per
    process: a worker pays it once, overlapped with its first episode's ingest and align; the driver and
    the stages before the graph never wait for it."""
    if _WARM:
        return

    def imports() -> None:
        try:
            import pytorch_kinematics  # noqa: F401
            import torch  # noqa: F401
        except Exception:  # noqa: BLE001 - the graph stage imports them again and reports the error
            pass

    _WARM.append(threading.Thread(target=imports, name="warm-imports", daemon=True))
    _WARM[0].start()


def process_episode(unit: EpisodePlan | Path, cfg: PipelineConfig, work_root: Path) -> EpisodeOutcome:
    """Ingest, align, graph and cot for one episode (a plan, or a whole log); the same function for
    every executor."""
    from annotator.stages.ingest import ingest_logs
    from annotator.stages.runner import EPISODE_STAGES, run_stage

    t0 = time.perf_counter()
    work = Workdir(Path(work_root))
    plan = _plan(unit)
    log, episode = plan.log, plan.episode
    if work.done_record(episode, "graph") is None:  # the graph stage will run: its imports in the background
        warm_graph_imports()
    stages: dict[str, str] = {}
    secs: dict[str, float] = {}
    stage = "ingest"
    remove_stale_temporaries(work.episode_dir(episode))
    buf = io.StringIO()
    try:
        with _captured() as buf:
            results = list(ingest_logs([plan], cfg, work))
        secs["ingest"] = round(time.perf_counter() - t0, 3)
        # ingest reports `skipped` when the episode's marker was already current
        stages["ingest"] = "skipped" if results and all(st.get("skipped") for _, st in results) else "done"
        work.write_log(episode, "ingest", f"{buf.getvalue()}{log}: {stages['ingest']}: {results}\n")
        for ep, _stats in results:
            for stage in EPISODE_STAGES:
                t_stage = time.perf_counter()
                with _captured() as buf:
                    res = run_stage(stage, ep, cfg, work)
                secs[stage] = round(time.perf_counter() - t_stage, 3)
                stages[stage] = "skipped" if res.skipped else "done"
                state = "skipped (current)" if res.skipped else "done"
                work.write_log(ep, stage, f"{buf.getvalue()}{state}: {res.stats}\n")
    except AnnotatorError as err:
        return _failed(
            work, log, episode, stage, stages, str(err), f"{buf.getvalue()}error: {err}\n", t0, secs
        )
    except Exception as err:  # a bug (or the machine: a full disk), the traceback in the log
        user = storage_error(err) if isinstance(err, OSError) else None
        if user is not None:
            return _failed(work, log, episode, stage, stages, str(user),
                           f"{buf.getvalue()}error: {user}\n{traceback.format_exc()}", t0, secs)
        reason = " ".join(
            f"internal error (a bug) in stage {stage}: {type(err).__name__}: {err} "
            f"(see {work.log_path(episode, stage)})".split()
        )
        return _failed(
            work, log, episode, stage, stages, reason, buf.getvalue() + traceback.format_exc(), t0, secs, bug=True
        )
    return EpisodeOutcome(str(log), episode, stages, "", time.perf_counter() - t0, secs)


def _failed(
    work: Workdir,
    log: Path,
    episode: str,
    stage: str,
    stages: dict[str, str],
    reason: str,
    text: str,
    t0: float,
    secs: dict[str, float],
    bug: bool = False,
) -> EpisodeOutcome:
    stages[stage] = "failed"
    work.mark_failed(episode, stage, reason)
    work.write_log(episode, stage, text)
    for later in STAGES[STAGES.index(stage) + 1 :]:  # an older failure further on is moot now: pending
        work.clear_failed(episode, later)
    return EpisodeOutcome(str(log), episode, stages, reason, time.perf_counter() - t0, secs, bug)


# ----------------------------------------------------------------------------------- progress


class _Progress:
    """One bar over every (episode, stage) of the run plus the shard build."""

    def __init__(self, work: Workdir, episodes: list[str]) -> None:
        import sys

        from tqdm import tqdm  # a manual bar in the style of annotator.progress

        self.work = work
        self.since = time.time() - 1.0
        self.pending = {(ep, s) for ep in episodes for s in STAGES}
        self.bar = tqdm(
            total=len(self.pending) + 1,
            desc="run",
            unit="stage",
            file=sys.stderr,
            disable=not sys.stderr.isatty(),
            dynamic_ncols=True,
        )
        self.failed = 0

    def _done(self, keys: Iterable[tuple[str, str]]) -> None:
        keys = [k for k in keys if k in self.pending]
        self.pending.difference_update(keys)
        if keys:
            self.bar.update(len(keys))

    def poll(self) -> None:
        if self.bar.disable:
            return
        seen = []
        for ep, s in self.pending:
            p = self.work.log_path(ep, s)
            try:
                if p.stat().st_mtime >= self.since:
                    seen.append((ep, s))
            except OSError:
                continue
        self._done(seen)

    def episode(self, outcome: EpisodeOutcome) -> None:
        self.failed += int(not outcome.ok)
        self._done([(outcome.episode, s) for s in STAGES])
        self.bar.set_postfix_str(f"failed {self.failed}" if self.failed else "")

    def close(self) -> None:
        self.bar.update(1)
        self.bar.close()


# ----------------------------------------------------------------------------------- executors

Runner = Callable[[EpisodePlan, PipelineConfig, Path], EpisodeOutcome]


def _run_local(
    units: list[EpisodePlan],
    cfg: PipelineConfig,
    opts: RunOptions,
    on_done: Callable[[EpisodeOutcome], None],
    poll: Callable[[], None],
    fn: Runner = process_episode,
) -> None:
    if opts.workers <= 1:
        for unit in units:
            on_done(fn(unit, cfg, opts.work))
        return
    ctx = mp.get_context("spawn")
    # The workers die with the driver and leave Ctrl-C to it (annotator.processes).
    pool = cf.ProcessPoolExecutor(max_workers=min(opts.workers, len(units)), mp_context=ctx,
                                  initializer=worker_init, initargs=(os.getpid(),))
    try:
        futures = {pool.submit(run_task, fn, unit, cfg, opts.work): unit for unit in units}
        pending = set(futures)
        while pending:
            done, pending = cf.wait(pending, timeout=POLL_S, return_when=cf.FIRST_COMPLETED)
            poll()
            for fut in sorted(done, key=lambda f: _plan(futures[f]).episode):
                try:
                    on_done(fut.result())
                except cf.process.BrokenProcessPool as err:  # a worker was killed (OOM killer, signal)
                    on_done(
                        _infrastructure_failure(opts.work, futures[fut], f"its worker process died ({err})")
                    )
    except BaseException:  # Ctrl-C, SIGTERM, an error: the workers stop now, not after the queue
        terminate_pool(pool)
        raise
    pool.shutdown(wait=True)


def _infrastructure_failure(work_root: Path, unit: EpisodePlan | Path, why: str) -> EpisodeOutcome:
    """The outcome of an episode whose worker died: recorded against the first stage not complete."""
    plan = _plan(unit)
    work, episode, log = Workdir(work_root), plan.episode, plan.log
    stage = next((s for s in STAGES if work.done_record(episode, s) is None), STAGES[-1])
    reason = " ".join(f"{log}: {why}; rerun to retry it".split())
    work.mark_failed(episode, stage, reason)
    return EpisodeOutcome(str(log), episode, {stage: "failed"}, reason)


# Loopback only, no token authentication, no usage statistics; the user's own values are kept. Ray
# reads them at its first import in the process (ray 2.61 locks RAY_AUTH_MODE in then): import via import_ray.
RAY_ENV = {"RAY_USAGE_STATS_ENABLED": "0", "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "RAY_AUTH_MODE": "disabled"}


def import_ray() -> Any:
    """``import ray`` with RAY_ENV set first; MissingExtraError without the ray extra."""
    for key, value in RAY_ENV.items():
        os.environ.setdefault(key, value)
    try:
        import ray
    except ImportError as err:
        raise MissingExtraError("ray", "ray", "--executor ray") from err
    return ray


def ray_init(address: str | None, num_cpus: int | None = None) -> Any:
    """Connect to a cluster at ``address`` or start a small local one on 127.0.0.1; return ``ray``."""
    ray = import_ray()
    if not ray.is_initialized():
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(
                include_dashboard=False,
                log_to_driver=False,
                object_store_memory=RAY_OBJECT_STORE_BYTES,
                num_cpus=num_cpus,
                _node_ip_address="127.0.0.1",
            )
    return ray


def _run_ray(
    units: list[EpisodePlan],
    cfg: PipelineConfig,
    opts: RunOptions,
    on_done: Callable[[EpisodeOutcome], None],
    poll: Callable[[], None],
    fn: Runner = process_episode,
) -> None:
    started_here = not _ray_is_initialized()
    ray = ray_init(opts.address, num_cpus=opts.workers)
    try:
        from ray.exceptions import RayError

        # Only a dead worker (infrastructure) is retried; an exception raised by a stage is a result
        # (process_episode catches them all), so retry_exceptions stays off.
        remote = ray.remote(num_cpus=1, max_retries=opts.max_retries, retry_exceptions=False)(fn)
        cfg_ref = ray.put(cfg)
        queue = list(units)
        in_flight: dict[Any, EpisodePlan] = {}
        while queue or in_flight:
            while queue and len(in_flight) < opts.workers:
                unit = queue.pop(0)
                in_flight[remote.remote(unit, cfg_ref, opts.work)] = unit
            done, _ = ray.wait(list(in_flight), num_returns=1, timeout=POLL_S)
            poll()
            for ref in done:
                unit = in_flight.pop(ref)
                try:
                    on_done(ray.get(ref))
                except RayError as err:  # the worker (or its node) died more often than max_retries
                    first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
                    on_done(
                        _infrastructure_failure(
                            opts.work,
                            unit,
                            f"the Ray task failed {opts.max_retries + 1} times ({type(err).__name__}: {first})",
                        )
                    )
    finally:
        if started_here:
            ray.shutdown()


def _ray_is_initialized() -> bool:
    try:
        ray = import_ray()
    except MissingExtraError:
        return False
    return bool(ray.is_initialized())


def run_pipeline(opts: RunOptions, cfg: PipelineConfig) -> RunResult:
    """Run every log through the episode stages on the chosen executor, then shard; the work folder
    locked. SIGINT or SIGTERM stop the workers at once and raise ``Interrupted`` (nothing recorded as
    failed; a rerun resumes)."""
    if not opts.logs:
        raise ConfigError("annotate run: no logs given; pass MCAP files, ROS 1 bags or ROS 2 bag folders")
    check_folder(opts.work, "--work")
    check_output(Path(opts.out), Path(opts.work))
    # Absolute paths: Ray workers (possibly on other nodes) do not share the driver's working folder.
    opts = dataclasses.replace(opts, work=Path(opts.work).resolve(), out=Path(opts.out).resolve())
    work = Workdir(opts.work)
    try:
        with work.lock(), stop_on_signals():
            return _run(opts, cfg, work)
    except (KeyboardInterrupt, Stop) as err:
        signum = err.signum if isinstance(err, Stop) else signal.SIGINT
        raise Interrupted(
            f"annotate run stopped by {signal.Signals(signum).name}: the workers were stopped and nothing is "
            f"recorded as failed; run the same command again to resume (work folder {opts.work})",
            signum,
        ) from None


def check_output(out: Path, work: Path) -> None:
    """``--out`` before the run: a folder (or nothing yet) on a writable filesystem, not the work folder."""
    from annotator.shards.builder import check_out_folder

    check_folder(out, "--out")
    o, w = out.resolve(), work.resolve()
    if o == w or w in o.parents or o in w.parents:
        raise WorkdirError(f"--out {out}: is, or overlaps, the work folder {work}; choose a separate folder")
    check_out_folder(out)
    where = next(p for p in (o, *o.parents) if p.exists())
    if not os.access(where, os.W_OK | os.X_OK):
        raise WorkdirError(f"--out {out}: {where} is not writable (a read-only filesystem or no permission); "
                           "choose a writable folder")


def _run(opts: RunOptions, cfg: PipelineConfig, work: Workdir) -> RunResult:
    t0 = time.perf_counter()
    work.save_pipeline(cfg)
    logs = sorted({Path(p).resolve() for p in opts.logs})
    units, unplannable = _plan_all(logs, cfg)
    owners: dict[str, list[Path]] = {}
    for ep, log in [(u.episode, u.log) for u in units] + [(episode_id(p), p) for p, _ in unplannable]:
        owners.setdefault(ep, []).append(log)
    clash = sorted(ep for ep, of in owners.items() if len(of) > 1)
    if clash:
        a, b = owners[clash[0]][:2]
        raise ConfigError(f"{a} and {b} map to the same episode id '{clash[0]}'; rename one of them")
    unplanned = [  # a log that cannot be split is a failed episode of its own
        _failed(work, p, episode_id(p), "ingest", {}, str(err), f"error: {err}\n", time.perf_counter(), {})
        for p, err in unplannable
    ]
    ids = list(owners)
    outcomes: list[EpisodeOutcome] = []
    bar = _Progress(work, ids)
    shards = _ShardFeed(work, cfg, opts, sorted(ids))

    def on_done(outcome: EpisodeOutcome) -> None:
        outcomes.append(outcome)
        bar.episode(outcome)
        shards.offer(outcome)

    try:
        for outcome in unplanned:
            on_done(outcome)
        if units and opts.executor == "local":
            _run_local(units, cfg, opts, on_done, bar.poll)
        elif units:
            _run_ray(units, cfg, opts, on_done, bar.poll)
        outcomes.sort(key=lambda o: o.episode)
        summary = shards.finish()
    finally:
        shards.close()
        bar.close()
    return RunResult(tuple(outcomes), summary, time.perf_counter() - t0)


def _plan_all(logs: list[Path], cfg: PipelineConfig) -> tuple[list[EpisodePlan], list[tuple[Path, AnnotatorError]]]:
    """Every log's episodes (``[episodes]``), and the logs that cannot be planned with their errors."""
    units: list[EpisodePlan] = []
    unplannable: list[tuple[Path, AnnotatorError]] = []
    for log in logs:
        try:
            units += plan_episodes(log, cfg)
        except AnnotatorError as err:
            unplannable.append((log, err))
    return units, unplannable


class _ShardFeed:
    """Builds the shards while the episodes run: each complete episode goes to one ShardBuilder on a
    background thread as soon as it and every episode before it (in episode order) have finished, so
    the shard writes overlap the remaining episodes. The shards equal ``build_shards`` over the complete
    episodes: a failed episode is left out (``include_failed``) or stops the build (no shards)."""

    def __init__(self, work: Workdir, cfg: PipelineConfig, opts: RunOptions, order: list[str]) -> None:
        self.work, self.cfg, self.opts, self.order = work, cfg, opts, order
        self.done: dict[str, EpisodeOutcome] = {}
        self.next = 0
        self.stopped = False  # a failed episode with include_failed=False: no shards
        self.error: BaseException | None = None
        self.builder: Any = None
        self.thread = cf.ThreadPoolExecutor(max_workers=1, thread_name_prefix="shards")

    def offer(self, outcome: EpisodeOutcome) -> None:
        self.done[outcome.episode] = outcome
        while self.next < len(self.order) and self.order[self.next] in self.done:
            o = self.done[self.order[self.next]]
            self.next += 1
            if o.ok and not self.stopped:
                self.thread.submit(self._add, o.episode)
            elif not o.ok and not self.opts.include_failed:
                self.stopped = True

    def _add(self, episode: str) -> None:  # on the shard thread only
        if self.error is not None:
            return
        try:
            if self.builder is None:
                from annotator.shards.builder import ShardBuilder

                for where in (self.opts.out.parent, self.opts.out):  # beside it, or inside a mount point
                    remove_stale_temporaries(where, prefix=f".{self.opts.out.name}.")
                self.builder = ShardBuilder(self.work, self.cfg, self.opts.out).__enter__()
            self.builder.add(episode)
        except BaseException as err:  # re-raised by finish(), in the calling thread
            self.error = err

    def finish(self) -> dict[str, Any]:
        """Wait for the shard thread; rename the shards into place (or drop them); the summary."""
        self.thread.shutdown(wait=True)
        if self.error is not None:
            raise self.error
        if self.builder is None or self.stopped:
            return {}
        summary: dict[str, Any] = self.builder.finish()
        return summary

    def close(self) -> None:
        """After finish() or an error: nothing half-written is left behind."""
        self.thread.shutdown(wait=True, cancel_futures=True)
        if self.builder is not None:
            self.builder.abort()
