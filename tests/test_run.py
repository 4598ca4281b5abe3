"""`annotate run` and `annotate status`: executors, resume, config changes, failures, Ray.

The work folders start from the session's staged fixtures (tests/_run_helpers.py): episode v1 complete
up to cot, v2 up to graph, so a run redoes only cheap stages and the counts say exactly what it did.
"""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest
from _run_helpers import PIPELINE, copy_work, start_python, tree_bytes, two_episode_template, wait_for
from conftest import ROOT, pipeline_text

from annotator.config import load_pipeline
from annotator.driver import RunOptions, RunResult, run_pipeline
from annotator.errors import ConfigError, MissingExtraError
from annotator.shards.builder import build_shards
from annotator.validate import validate_shards
from annotator.workdir import Workdir
from annotator.workstatus import status_report


@pytest.fixture(scope="module")
def template(
    staged_work: Callable[..., Path], sim_log: Callable[..., Path], tmp_path_factory: pytest.TempPathFactory
) -> tuple[Path, tuple[Path, Path]]:
    return two_episode_template(staged_work, sim_log, tmp_path_factory.mktemp("run"))


def counts(res: RunResult, stage: str) -> tuple[int, int, int]:
    c = res.counts()[stage]
    return c["done"], c["skipped"], c["failed"]


def run(logs: tuple[Path, ...], work: Path, out: Path, pipeline: Path = PIPELINE, **kw: object) -> RunResult:
    return run_pipeline(RunOptions(logs=logs, work=work, out=out, **kw), load_pipeline(pipeline))  # type: ignore[arg-type]


def test_local_run_then_rerun_skips_everything(
    template: tuple[Path, tuple[Path, Path]], tmp_path: Path
) -> None:
    tpl, logs = template
    work = copy_work(tpl, tmp_path / "W")
    res = run(logs, work, tmp_path / "S", workers=2)
    assert res.ok, res.render()
    for s in ("ingest", "align", "graph"):
        assert counts(res, s) == (0, 2, 0)
    assert counts(res, "cot") == (1, 1, 0)  # only v2's cot was missing
    assert res.shard_summary["episodes"] == 2 and validate_shards(tmp_path / "S").ok
    eps = [
        json.loads(line)["episode"] for line in (tmp_path / "S/meta/episodes.jsonl").read_text().splitlines()
    ]
    assert eps == [p.stem for p in logs]
    # what the stages printed went to their logs, one per episode and stage
    assert "frames" in (work / "logs" / f"{logs[1].stem}.align.log").read_text()
    before = tree_bytes(tmp_path / "S")
    # written while the episodes ran, the shards are those `annotate shard` builds afterwards
    build_shards(Workdir(work), load_pipeline(PIPELINE), [p.stem for p in logs], tmp_path / "S_batch")
    assert tree_bytes(tmp_path / "S_batch") == before

    again = run(logs, work, tmp_path / "S", workers=1)
    assert all(counts(again, s) == (0, 2, 0) for s in ("ingest", "align", "graph", "cot"))
    assert tree_bytes(tmp_path / "S") == before
    st = status_report(work)
    assert all(c == {"done": 2, "stale": 0, "failed": 0, "pending": 0} for c in st.counts().values())
    assert "done" in st.render() and "FAILED" not in st.render()


def test_config_change_redoes_that_stage_and_later_ones(
    template: tuple[Path, tuple[Path, Path]], tmp_path: Path
) -> None:
    tpl, logs = template
    work = copy_work(tpl, tmp_path / "W")
    assert run(logs, work, tmp_path / "S", workers=1).ok
    cot_before = {p.stem: (work / "episodes" / p.stem / "cot" / "cot.parquet").read_bytes() for p in logs}
    toml = tmp_path / "p.toml"
    text = pipeline_text()
    assert "seed = 0" not in text
    toml.write_text(text.replace("[cot]\n", "[cot]\nseed = 7\n"))

    res = run(logs, work, tmp_path / "S", pipeline=toml, workers=1)
    for s in ("ingest", "align", "graph"):
        assert counts(res, s) == (0, 2, 0)
    assert counts(res, "cot") == (2, 0, 0)
    changed = [
        p.stem
        for p in logs
        if (work / "episodes" / p.stem / "cot" / "cot.parquet").read_bytes() != cot_before[p.stem]
    ]
    assert changed, "another phrasing seed changed no CoT text at all"

    # back to the original config: the seed-7 output is not reused, cot is redone, identical to before
    res = run(logs, work, tmp_path / "S", workers=1)
    assert counts(res, "cot") == (2, 0, 0) and counts(res, "graph") == (0, 2, 0)
    assert {
        p.stem: (work / "episodes" / p.stem / "cot" / "cot.parquet").read_bytes() for p in logs
    } == cot_before

    # a [shard] change redoes no episode stage, only the shards
    toml.write_text(text.replace("[shard]\n", "[shard]\nzstd_level = 9\n"))
    res = run(logs, work, tmp_path / "S", pipeline=toml, workers=1)
    assert all(counts(res, s) == (0, 2, 0) for s in ("ingest", "align", "graph", "cot"))
    info = json.loads((tmp_path / "S/meta/info.json").read_text())
    assert info["pipeline"]["config"]["shard"]["zstd_level"] == 9


def test_upstream_config_change_redoes_from_that_stage_on(
    sim_log: Callable[..., Path], tmp_path: Path
) -> None:
    """[graph] redoes graph and cot; [align] redoes align, graph and cot; ingest is kept (a short log)."""
    log = sim_log(seconds=1.0)
    work, out = tmp_path / "W", tmp_path / "S"
    first = run((log,), work, out, workers=1)
    assert all(counts(first, s) == (1, 0, 0) for s in ("ingest", "align", "graph", "cot")), first.render()
    text = pipeline_text()
    toml = tmp_path / "p.toml"
    edits: list[tuple[Callable[[str], str], tuple[str, ...]]] = [
        (lambda t: t.replace("[graph]\n", "[graph]\nmin_score = 0.5\n"), ("graph", "cot")),
        (
            lambda t: t.replace("state_max_gap_ms = 20.0", "state_max_gap_ms = 15.0"),
            ("align", "graph", "cot"),
        ),
    ]
    for edit, redone in edits:
        assert edit(text) != text
        toml.write_text(edit(text))
        res = run((log,), work, out, pipeline=toml, workers=1)
        assert res.ok, res.render()
        for s in ("ingest", "align", "graph", "cot"):
            assert counts(res, s) == ((1, 0, 0) if s in redone else (0, 1, 0)), (s, res.counts())


def test_failed_episode_does_not_stop_the_others(
    template: tuple[Path, tuple[Path, Path]], tmp_path: Path, sim_log: Callable[..., Path]
) -> None:
    tpl, logs = template
    work = copy_work(tpl, tmp_path / "W")
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    text = tmp_path / "notes.mcap"
    text.write_text("not a log\n" * 50)
    env = {**os.environ, "MUJOCO_GL": "egl"}
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "annotator.cli",
            "run",
            *map(str, logs),
            str(empty),
            str(text),
            "--pipeline",
            str(PIPELINE),
            "--work",
            str(work),
            "--out",
            str(tmp_path / "S"),
        ],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 2, res.stdout + res.stderr
    failed = [line for line in res.stdout.splitlines() if "FAILED" in line]
    assert len(failed) == 2 and str(empty) in failed[0] and str(text) in failed[1], res.stdout
    assert "empty file" in failed[0] and "not a log" in failed[1]
    # shards from the two complete episodes (the first episode in id order, 'empty', failed)
    info = json.loads((tmp_path / "S/meta/info.json").read_text())
    assert info["totals"]["episodes"] == 2
    build_shards(Workdir(work), load_pipeline(PIPELINE), [p.stem for p in logs], tmp_path / "S_batch")
    assert tree_bytes(tmp_path / "S_batch") == tree_bytes(tmp_path / "S")

    st = subprocess.run(
        [sys.executable, "-m", "annotator.cli", "status", "--work", str(work)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert st.returncode == 0, st.stderr
    lines = [line for line in st.stdout.splitlines() if line.strip().startswith("FAILED")]
    assert len(lines) == 2
    assert "FAILED empty [ingest]: " in lines[0] and "empty file" in lines[0]
    assert f"log: {work / 'logs' / 'empty.ingest.log'}" in lines[0]
    assert (work / "logs" / "empty.ingest.log").read_text().startswith("error: ")
    report = status_report(work)
    assert report.table["empty"] == {
        "ingest": "failed",
        "align": "pending",
        "graph": "pending",
        "cot": "pending",
    }
    assert report.counts()["cot"] == {"done": 2, "stale": 0, "failed": 0, "pending": 2}

    # --strict: no shards at all when an episode failed
    strict = run((*logs, empty), work, tmp_path / "S2", workers=1, include_failed=False)
    assert not strict.ok and not strict.shard_summary and not (tmp_path / "S2").exists()
    assert "none written" in strict.render()

    # fixing the log (here: a short simulated one) clears the failure on the next run
    empty.unlink()
    empty.write_bytes(sim_log(seconds=1.0).read_bytes())
    res2 = run((*logs, empty), work, tmp_path / "S", workers=1)
    assert counts(res2, "ingest")[0] == 1 and "empty" in status_report(work).table
    assert status_report(work).table["empty"]["ingest"] == "done"
    assert not (work / "status" / "empty.ingest.failed.json").exists()


KILLED_RUN = """
import sys, time
from pathlib import Path
import annotator.stages.cot as cot
from annotator.config import load_pipeline
from annotator.driver import RunOptions, run_pipeline

work, out, signal_file, slow_episode, *logs = sys.argv[1:]
real = cot.run

def run(episode, cfg, wd):
    if episode == slow_episode:  # midway through writing this episode's cot output: wait to be killed
        with wd.stage_output(episode, "cot") as tmp:
            (tmp / "cot.parquet").write_bytes(b"PAR1 partial")
            Path(signal_file).touch()
            time.sleep(600)
    return real(episode, cfg, wd)

cot.run = run
run_pipeline(RunOptions(logs=tuple(map(Path, logs)), work=Path(work), out=Path(out), workers=1),
             load_pipeline("pipelines/sim_food_preparation.toml"))
"""


def test_resume_after_a_kill_redoes_only_the_unfinished_episode(
    template: tuple[Path, tuple[Path, Path]], tmp_path: Path
) -> None:
    tpl, logs = template
    v1, v2 = (p.stem for p in logs)
    work = copy_work(tpl, tmp_path / "W", drop=((v1, "cot"),))  # both episodes need their cot
    sig = tmp_path / "killed-here"
    proc = start_python(KILLED_RUN, work, tmp_path / "S", sig, v2, *logs)
    try:
        wait_for(sig, proc)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert (work / "episodes" / v1 / "cot" / "DONE.json").is_file()  # v1 finished before the kill
    assert not (work / "episodes" / v2 / "cot").exists()
    assert [p.name for p in (work / "episodes" / v2).iterdir() if ".cot.tmp-" in p.name]  # the killed write
    assert not (tmp_path / "S").exists()
    assert status_report(work).table[v2]["cot"] == "pending"

    res = run(logs, work, tmp_path / "S", workers=1)
    assert res.ok, res.render()
    assert counts(res, "cot") == (1, 1, 0)  # v2 redone, v1 kept
    assert all(counts(res, s) == (0, 2, 0) for s in ("ingest", "align", "graph"))
    assert [o.stages["cot"] for o in res.outcomes] == ["skipped", "done"]
    assert not [p for p in (work / "episodes" / v2).iterdir() if p.name.startswith(".")]  # stale temp removed
    assert validate_shards(tmp_path / "S").ok


def test_bad_options(template: tuple[Path, tuple[Path, Path]], tmp_path: Path) -> None:
    _tpl, logs = template
    for kw, key in (({"executor": "dask"}, "--executor"), ({"workers": 0}, "--workers")):
        with pytest.raises(ConfigError, match=key):
            run(logs, tmp_path / "W", tmp_path / "S", **kw)
    twin = tmp_path / "other" / logs[0].name
    twin.parent.mkdir()
    twin.write_bytes(b"")
    with pytest.raises(ConfigError, match="same episode id"):
        run((logs[0], twin), tmp_path / "W", tmp_path / "S")
    assert not (tmp_path / "S").exists()


# ------------------------------------------------------------------------------------------ Ray


def _flaky(attempts: Path) -> Callable[[Path, object, Path], object]:
    """process_episode, but the worker process dies on v2's first attempt and on every 'doomed' log."""

    def flaky(log: Path, cfg: object, work_root: Path) -> object:
        import os as _os
        from pathlib import Path as _Path

        from annotator.driver import process_episode

        d = _Path(attempts)
        d.mkdir(exist_ok=True)
        n = len(list(d.glob(f"{_Path(log).stem}.*")))
        (d / f"{_Path(log).stem}.{n}").touch()
        if "doomed" in str(log) or ("_v2_" in str(log) and n == 0):
            _os._exit(1)  # an infrastructure failure: the worker is gone
        return process_episode(log, cfg, work_root)  # type: ignore[arg-type]

    return flaky


@pytest.mark.ray
def test_ray_matches_local_and_retries_only_infrastructure_failures(
    template: tuple[Path, tuple[Path, Path]], tmp_path: Path
) -> None:
    from annotator.driver import EpisodeOutcome, _run_ray, ray_init

    try:
        ray = ray_init(None, num_cpus=2)  # sets Ray's environment before importing it
    except MissingExtraError:
        pytest.skip("the ray extra is not installed")

    tpl, logs = template
    try:
        local = run(logs, copy_work(tpl, tmp_path / "WL"), tmp_path / "SL", executor="local", workers=2)
        assert local.ok, local.render()
        res = run(logs, copy_work(tpl, tmp_path / "WR"), tmp_path / "SR", executor="ray", workers=2)
        assert res.ok, res.render()
        assert counts(res, "cot") == (1, 1, 0) and counts(res, "graph") == (0, 2, 0)
        assert tree_bytes(tmp_path / "SR") == tree_bytes(tmp_path / "SL")
        assert ray.is_initialized()  # a cluster the caller started is left running
        assert [n["NodeManagerAddress"] for n in ray.nodes()] == ["127.0.0.1"]  # loopback only

        empty = tmp_path / "empty.mcap"
        empty.write_bytes(b"")
        doomed = tmp_path / "doomed.mcap"
        doomed.write_bytes(logs[0].read_bytes())
        work = copy_work(tpl, tmp_path / "WF")
        outcomes: list[EpisodeOutcome] = []
        opts = RunOptions(logs=(), work=work, out=tmp_path / "SF", executor="ray", workers=2, max_retries=1)
        _run_ray(
            [*logs, empty, doomed],
            load_pipeline(PIPELINE),
            opts,
            outcomes.append,
            lambda: None,
            fn=_flaky(tmp_path / "attempts"),
        )  # type: ignore[arg-type]
    finally:
        ray.shutdown()
    by = {o.episode: o for o in outcomes}
    tries = {ep: len(list((tmp_path / "attempts").glob(f"{ep}.*"))) for ep in by}
    v1, v2 = (p.stem for p in logs)
    assert tries == {v1: 1, v2: 2, "empty": 1, "doomed": 2}  # retried: dead workers only, at most 1 + 1
    assert by[v1].ok and by[v2].ok and by[v2].stages["cot"] == "done"
    assert by["empty"].stages == {"ingest": "failed"} and "empty file" in by["empty"].reason  # not retried
    assert not by["doomed"].ok and "failed 2 times" in by["doomed"].reason and "\n" not in by["doomed"].reason
    assert by["doomed"].stages == {"ingest": "failed"}
    assert status_report(work).failures[("doomed", "ingest")] == by["doomed"].reason


@pytest.mark.ray
@pytest.mark.slow
def test_ray_from_the_console_script_matches_local(
    template: tuple[Path, tuple[Path, Path]], tmp_path: Path
) -> None:
    """`annotate run --executor ray` as a user runs it: the installed console script in a fresh process
    whose environment has no RAY_* variable (the CLI sets Ray's before ray is first imported)."""
    if importlib.util.find_spec("ray") is None:
        pytest.skip("the ray extra is not installed")
    annotate = Path(sys.executable).with_name("annotate")
    assert annotate.is_file(), f"{annotate}: the console script is not installed (pip install -e .)"
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_")}
    env |= {"PYTHONPATH": str(ROOT), "MUJOCO_GL": "egl"}
    tpl, logs = template
    for executor in ("local", "ray"):
        work = copy_work(tpl, tmp_path / f"W_{executor}")
        args = ["run", *map(str, logs), "--pipeline", str(PIPELINE), "--work", str(work)]
        args += ["--out", str(tmp_path / f"S_{executor}"), "--executor", executor, "--workers", "2"]
        res = subprocess.run(
            [str(annotate), *args], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600
        )
        assert res.returncode == 0 and "Traceback" not in res.stderr, (executor, res.stdout, res.stderr)
        assert "cot" in res.stdout, res.stdout
    assert tree_bytes(tmp_path / "S_ray") == tree_bytes(tmp_path / "S_local")
