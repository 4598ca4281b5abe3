"""The ``annotate`` command line: one thin function per verb over typed functions.

Errors a user can cause (``AnnotatorError``) and faults of the machine (``errors.storage_error``: a full
disk, read-only, permissions, a file where a folder is expected) print one line and exit 2; an
interrupted ``run`` prints one line and exits 130 (SIGINT) or 143 (SIGTERM); anything else is a bug,
printed with its traceback, exit 1 (docs/errors.md). Heavy modules are imported inside the verbs that
need them.
"""

from __future__ import annotations

import importlib
import sys
import traceback
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Annotated, cast

import typer

from annotator.errors import AnnotatorError

if TYPE_CHECKING:
    from annotator.config import PipelineConfig
    from annotator.workdir import Workdir

app = typer.Typer(
    name="annotate",
    help="Turn bimanual teleoperation logs into GraphCoT-VLA training data.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)

WorkOpt = Annotated[Path, typer.Option("--work", "-w", help="The work folder.")]
PipelineOpt = Annotated[Path, typer.Option("--pipeline", "-p", help="The pipeline TOML (pipelines/*.toml).")]
EpisodeOpt = Annotated[
    list[str] | None, typer.Option("--episode", "-e", help="Only these episodes (default: all).")
]


def _episodes(work: Path, only: list[str] | None) -> tuple[Workdir, PipelineConfig, list[str]]:
    from annotator.errors import WorkdirError
    from annotator.workdir import Workdir

    wd = Workdir(work)
    cfg = wd.load_pipeline()
    eps = wd.episodes()
    if only:
        missing = sorted(set(only) - set(eps))
        if missing:
            raise WorkdirError(f"{work}: episode '{missing[0]}' is not ingested (known: {', '.join(eps) or 'none'})")
        eps = [e for e in eps if e in only]
    if not eps:
        raise WorkdirError(f"{work}: no ingested episodes; run 'annotate ingest LOG --pipeline P.toml --work {work}'")
    return wd, cfg, eps


def _run_episode_stage(stage: str, work: Path, only: list[str] | None, force: bool) -> None:
    from annotator.progress import progress
    from annotator.stages.runner import run_stage

    wd, cfg, eps = _episodes(work, only)
    with wd.lock():
        for ep in progress(eps, desc=stage, unit="episode"):
            res = run_stage(stage, ep, cfg, wd, force=force)
            state = "current, skipped" if res.skipped else "done"
            typer.echo(f"{stage} {ep}: {state} {_summary(res.stats)}")


def _summary(stats: dict[str, object]) -> str:
    keys = [k for k, v in stats.items() if isinstance(v, int | float | str)][:6]
    return " ".join(f"{k}={stats[k]}" for k in keys)


@app.command()
def sim(
    task: Annotated[str, typer.Option(help="food_preparation or outfit_selection")] = "food_preparation",
    variant: Annotated[int, typer.Option(help="Object availability variant 1, 2 or 3 (the paper's table)")] = 1,
    episodes: Annotated[int, typer.Option(help="Number of episodes (one log each)")] = 1,
    seconds: Annotated[float, typer.Option(help="Episode length in simulated seconds")] = 8.0,
    resolution: Annotated[str, typer.Option(help="Camera resolution WxH")] = "320x240",
    format: Annotated[str, typer.Option("--format", help="mcap, rosbag2 or rosbag1")] = "mcap",
    seed: Annotated[int, typer.Option(help="Seed of placements, clocks and drops")] = 0,
    out: Annotated[Path, typer.Option(help="Output folder")] = Path("sim_logs"),
) -> None:
    """Simulate teleoperation episodes of the two-arm robot and write real logs."""
    from annotator.sim.generate import SimOptions, simulate
    from annotator.workdir import check_folder

    check_folder(out, "--out")

    opts = SimOptions.parse(
        task=task, variant=variant, episodes=episodes, seconds=seconds, resolution=resolution,
        fmt=format, seed=seed, out=out,
    )
    for path in simulate(opts):
        typer.echo(str(path))


@app.command()
def inspect(
    logs: Annotated[list[Path], typer.Argument(help="MCAP files, ROS 1 bags or ROS 2 bag folders")],
    pipeline_draft: Annotated[
        Path | None, typer.Option("--pipeline-draft", help="Write a pipeline TOML guessed from the logs here")
    ] = None,
    force: Annotated[bool, typer.Option(help="Overwrite an existing --pipeline-draft file")] = False,
) -> None:
    """What each log holds: topics, types, counts, rates, stamps, image sizes; optionally a pipeline draft."""
    from annotator.inspect import survey_logs
    from annotator.pipeline_draft import check_target, write_draft

    if pipeline_draft is not None:
        check_target(pipeline_draft, force)
    surveys = []
    for text, survey in survey_logs(logs):  # raises the first unreadable log's error at the end
        typer.echo(text)
        surveys.append(survey)
    if pipeline_draft is not None:
        write_draft([s for s in surveys if s is not None], pipeline_draft, force=force)
        typer.echo(f"pipeline draft: {pipeline_draft} (check every GUESS, fill every TODO)")


@app.command()
def ingest(
    logs: Annotated[list[Path], typer.Argument(help="MCAP files, ROS 1 bags, ROS 2 bag folders or LeRobot dataset folders")],
    pipeline: PipelineOpt,
    work: WorkOpt,
) -> None:
    """Read logs into per-stream Parquet tables, one episode per log (or per [episodes] window)."""
    from annotator.config import load_pipeline
    from annotator.stages.ingest import ingest_logs
    from annotator.workdir import Workdir

    cfg = load_pipeline(pipeline)
    wd = Workdir(work)
    with wd.lock():
        for ep, stats in ingest_logs(logs, cfg, wd):
            typer.echo(f"ingest {ep}: {_summary(stats)}")


@app.command()
def align(work: WorkOpt, episode: EpisodeOpt = None, force: bool = False) -> None:
    """Align every stream to the reference camera's 30 Hz frames."""
    _run_episode_stage("align", work, episode, force)


@app.command()
def graph(work: WorkOpt, episode: EpisodeOpt = None, force: bool = False) -> None:
    """Build the per-frame Pose-Object Graph (detections, depth, forward kinematics)."""
    _run_episode_stage("graph", work, episode, force)


@app.command()
def cot(work: WorkOpt, episode: EpisodeOpt = None, force: bool = False) -> None:
    """Write the structured chain-of-thought of every frame."""
    _run_episode_stage("cot", work, episode, force)


@app.command()
def shard(
    work: WorkOpt,
    out: Annotated[Path, typer.Option("--out", "-o", help="The shard folder")],
    episode: EpisodeOpt = None,
) -> None:
    """Join frames, graphs and CoT into Parquet shards with meta/ (info, episodes, stats, split)."""
    from annotator.shards.builder import build_shards
    from annotator.workdir import check_folder

    check_folder(out, "--out")
    wd, cfg, eps = _episodes(work, episode)
    with wd.lock():
        summary = build_shards(wd, cfg, eps, out)
    typer.echo(f"shard: {_summary(summary)}")


@app.command()
def export(
    shards: Annotated[Path, typer.Option("--shards", help="A shard folder (the --out of shard/run)")],
    out: Annotated[Path, typer.Option("--out", "-o", help="The dataset folder to write")],
    format: Annotated[str, typer.Option("--format", help="lerobot")] = "lerobot",
    version: Annotated[str, typer.Option("--version", help="LeRobot dataset version: v3.0 or v2.1")] = "v3.0",
    video_codec: Annotated[str, typer.Option("--video-codec", help="av1 (LeRobot's default) or h264")] = "av1",
    rename: Annotated[str | None, typer.Option(help="Camera names in the dataset, e.g. head=cam_high,...")] = None,
    depth: Annotated[bool, typer.Option(help="Also export depth as lossless uint16 features (slow to train on)")] = False,
) -> None:
    """Export shards as a LeRobot dataset (videos, meta/, stats; graph and CoT as per-frame features)."""
    from annotator.lerobot.export import ExportOptions, export_lerobot

    opts = ExportOptions.parse(shards, out, format, version, video_codec, rename, depth)
    typer.echo(export_lerobot(opts).render())


@app.command()
def calibrate(work: WorkOpt, episode: EpisodeOpt = None) -> None:
    """Calibration self-check: project each end effector into the head image, report pixel error."""
    from annotator.perception.calibration import calibration_report

    wd, cfg, eps = _episodes(work, episode)
    for ep in eps:
        typer.echo(calibration_report(wd, cfg, ep).render())


@app.command()
def validate(shards: Annotated[Path, typer.Argument(help="A shard folder (the --out of shard/run)")]) -> None:
    """Check a shard folder the way a trainer relies on it; exit non-zero on any problem."""
    from annotator.validate import validate_shards

    report = validate_shards(shards)
    typer.echo(report.render())
    if not report.ok:
        raise typer.Exit(2)


@app.command()
def view(
    work: Annotated[Path | None, typer.Option("--work", "-w", help="A work folder")] = None,
    shards: Annotated[Path | None, typer.Option("--shards", help="A shard folder")] = None,
    episode: Annotated[str | None, typer.Option("--episode", "-e", help="Episode id (work) or index (shards)")] = None,
    save: Annotated[Path | None, typer.Option("--save", help="Write an .rrd file instead of opening a viewer")] = None,
    connect: Annotated[str | None, typer.Option("--connect", help="gRPC URL of a running viewer")] = None,
    memory_limit: Annotated[str, typer.Option(help="Memory limit of a spawned viewer")] = "2GB",
) -> None:
    """Inspect an episode in Rerun: cameras, depth, the 3D graph, the CoT and the alignment."""
    from annotator.view import ViewOptions, view_episode

    view_episode(ViewOptions(work=work, shards=shards, episode=episode, save=save, connect=connect,
                             memory_limit=memory_limit))


@app.command()
def train(
    shards: Annotated[Path, typer.Option("--shards", help="A shard folder")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Checkpoint and log folder")],
    steps: Annotated[int, typer.Option(help="Optimisation steps")] = 300,
    batch_size: Annotated[int, typer.Option(help="Samples per step")] = 16,
    cot_dropout: Annotated[float, typer.Option(help="CoT supervision dropout probability p")] = 0.5,
    workers: Annotated[int, typer.Option(help="DataLoader workers")] = 0,
    seed: Annotated[int, typer.Option(help="Seed")] = 0,
    ablate: Annotated[str | None, typer.Option(help="Train without the 'graph' tokens or without the 'cot'")] = None,
    max_cot_tokens: Annotated[int, typer.Option(help="CoT bytes learnt (and generated), from its start")] = 160,
    open_loop: Annotated[bool, typer.Option(help="Print the open-loop metrics on the validation split")] = True,
) -> None:
    """Train the small GraphCoT-style model on shards (CPU, minutes); then the open-loop metrics."""
    from annotator.train.loop import TrainOptions, train_model

    result = train_model(TrainOptions(shards=shards, out=out, steps=steps, batch_size=batch_size,
                                      cot_dropout=cot_dropout, workers=workers, seed=seed, ablate=ablate or "",
                                      max_cot_tokens=max_cot_tokens))
    typer.echo(result.render())
    if open_loop:
        _open_loop(shards, result.checkpoint, out / "open_loop.json", ablate or "full", seed)


def _open_loop(shards: Path, checkpoint: Path, out: Path, name: str, seed: int) -> None:
    from annotator.errors import WorkdirError
    from annotator.eval.metrics import OpenLoopOptions, open_loop_metrics
    from annotator.eval.report import render_open_loop
    from annotator.workdir import atomic_write_json

    try:
        metrics = open_loop_metrics(OpenLoopOptions(shards=shards, checkpoint=checkpoint, seed=seed))
    except WorkdirError as err:
        typer.echo(f"open loop: skipped ({err})")
        return
    atomic_write_json(out, metrics)
    typer.echo(f"open loop on the validation split ({out}):\n{render_open_loop({name: metrics})}")


def _variants(values: list[str]) -> tuple[int, ...]:
    from annotator.eval.env import EvalError

    out: list[int] = []
    for v in ",".join(values).replace(" ", ",").split(","):
        if not v:
            continue
        if not v.isdigit():
            raise EvalError(f"annotate eval: --variant '{v}': expected 1, 2 or 3")
        out.append(int(v))
    return tuple(dict.fromkeys(out))


@app.command(name="eval")
def eval_(
    task: Annotated[str, typer.Option(help="food_preparation or outfit_selection")] = "food_preparation",
    variant: Annotated[list[str] | None, typer.Option(help="Variants: --variant 1 2 3, --variant 1,2 or repeated")] = None,
    more_variants: Annotated[list[str] | None, typer.Argument(hidden=True, help="(the rest of --variant V V ...)")] = None,
    trials: Annotated[int, typer.Option(help="Trials per variant")] = 10,
    seed: Annotated[int, typer.Option(help="Seed: trial i has the scene of 'annotate sim --seed S' episode i")] = 0,
    out: Annotated[Path, typer.Option("--out", "-o", help="Results folder (results.json)")] = Path("eval"),
    policy: Annotated[str, typer.Option(help="checkpoint, scripted or hold")] = "checkpoint",
    checkpoint: Annotated[Path | None, typer.Option(help="DIR/checkpoint.pt of 'annotate train'")] = None,
    time_limit: Annotated[float, typer.Option(help="Simulated seconds per trial")] = 8.0,
    cot_every: Annotated[int, typer.Option(help="Also regenerate the CoT every K steps (0: at subtask changes)")] = 0,
    execute: Annotated[int, typer.Option(help="Actions of each chunk executed before asking again")] = 1,
    resolution: Annotated[str | None, typer.Option(help="WIDTHxHEIGHT (default: the checkpoint's)")] = None,
    pipeline: PipelineOpt | None = None,
    open_loop: Annotated[bool, typer.Option(help="Open-loop metrics of --checkpoint on --shards instead")] = False,
    shards: Annotated[Path | None, typer.Option(help="Shard folder (--open-loop)")] = None,
) -> None:
    """Closed-loop trials in the simulator, judged from its state; results.json and a table per variant."""
    from annotator.eval.closed_loop import EvalOptions, run_eval
    from annotator.eval.env import EvalError

    if open_loop:
        if checkpoint is None or shards is None:
            raise EvalError("annotate eval --open-loop: give --checkpoint DIR/checkpoint.pt and --shards S")
        _open_loop(shards, checkpoint, out / "open_loop.json", checkpoint.parent.name, seed)
        return
    variants = _variants([*(variant or []), *(more_variants or [])]) or (1, 2, 3)
    opts = EvalOptions.parse(task=task, variants=variants, trials=trials, seed=seed, out=out,
                             policy=policy, checkpoint=checkpoint, time_limit_s=time_limit, cot_every=cot_every,
                             execute=execute, resolution=resolution, pipeline=pipeline,
                             command=" ".join(["annotate", *sys.argv[1:]]))
    typer.echo(run_eval(opts).render())


@app.command()
def run(
    logs: Annotated[list[Path], typer.Argument(help="MCAP files, ROS 1 bags, ROS 2 bag folders or LeRobot dataset folders")],
    pipeline: PipelineOpt,
    work: WorkOpt,
    out: Annotated[Path, typer.Option("--out", "-o", help="The shard folder")],
    executor: Annotated[str, typer.Option(help="local (process pool) or ray")] = "local",
    workers: Annotated[int, typer.Option(help="Parallel episodes")] = 2,
    address: Annotated[str | None, typer.Option(help="Ray cluster address (default: start a local one)")] = None,
    strict: Annotated[bool, typer.Option(help="Build no shards when any episode failed")] = False,
) -> None:
    """The whole pipeline over many episodes: ingest, align, graph, cot per episode, then shard."""
    from annotator.config import load_pipeline
    from annotator.driver import Executor, RunOptions, run_pipeline

    cfg = load_pipeline(pipeline)
    result = run_pipeline(RunOptions(logs=tuple(logs), work=work, out=out, executor=cast(Executor, executor), workers=workers,
                                     address=address, include_failed=not strict), cfg)
    typer.echo(result.render())
    if result.exit_code:  # 2: episodes failed on their input; 1: on a bug (traceback in the stage's log)
        raise typer.Exit(result.exit_code)


@app.command()
def status(work: WorkOpt) -> None:
    """What is done, pending and failed in a work folder, with each failure's reason and log."""
    from annotator.workstatus import status_report

    typer.echo(status_report(work).render())


def _click_modules() -> list[ModuleType]:
    """The click modules whose exceptions typer may raise: typer >= 0.29 bundles its own click
    (``typer._click``, whose exceptions are not subclasses of the click package's), older typers use
    the click package. Both are looked up, so either kind of typer works."""
    mods = []
    for name in ("typer._click.exceptions", "click.exceptions"):
        try:
            mods.append(importlib.import_module(name))
        except ImportError:
            continue
    return mods


def _usage_error(err: BaseException) -> int | None:
    """Print a click exception the click way in at most 3 lines (usage, hint, ``Error: ...``) and
    return exit code 2; None when ``err`` is not a click exception. Bare ``annotate`` prints its help."""
    mods = [m for m in _click_modules() if isinstance(err, m.ClickException)]
    if not mods:
        return None
    mod = mods[0]
    if isinstance(err, getattr(mod, "NoArgsIsHelpError", ())):
        err.show()  # type: ignore[attr-defined]
        return 2
    lines = []
    ctx = getattr(err, "ctx", None)
    if isinstance(err, mod.UsageError) and ctx is not None:
        lines.append(" ".join(ctx.get_usage().split()))
        if ctx.command.get_help_option(ctx) is not None:
            lines.append(f"Try '{ctx.command_path} {ctx.help_option_names[0]}' for help.")
    lines.append("Error: " + " ".join(err.format_message().split()))  # type: ignore[attr-defined]
    typer.echo("\n".join(lines), err=True)
    return 2


def main() -> None:
    """Console entry point: maps errors to one line and an exit code.

    Usage errors (a missing or malformed option, an unknown option or verb): usage, hint and
    ``Error: ...``, exit 2. ``AnnotatorError``: ``error: ...``, exit 2. Anything else is a bug:
    traceback, exit 1.
    """
    try:
        code = app(standalone_mode=False)
        # standalone_mode=False makes click *return* a typer.Exit's code instead of raising it.
        if isinstance(code, int) and code:
            sys.exit(code)
    except AnnotatorError as err:
        typer.echo(f"{err.label}: {err}", err=True)
        sys.exit(err.exit_code)
    except OSError as err:  # the machine (a full disk, read-only, permissions): one line; else a bug
        from annotator.errors import storage_error

        user = storage_error(err)
        if user is None:
            traceback.print_exc()
            sys.exit(1)
        typer.echo(f"error: {user}", err=True)
        sys.exit(user.exit_code)
    except (typer.Exit, SystemExit) as ex:
        code = getattr(ex, "exit_code", getattr(ex, "code", 0))
        sys.exit(code if isinstance(code, int) else 1)
    except (typer.Abort, KeyboardInterrupt):
        typer.echo("aborted", err=True)
        sys.exit(130)
    except Exception as err:  # a usage error, or a bug: show everything
        usage = _usage_error(err)
        if usage is not None:
            sys.exit(usage)
        traceback.print_exc()
        sys.exit(1)


if __name__ == "__main__":
    main()
