"""Exit codes of the console script: 1 only for bugs, the same in ``annotate run`` and in a single stage;
2 for bad input (a run whose episodes failed on their input); 0 otherwise.

A bug is planted with a ``sitecustomize`` on PYTHONPATH (it runs in the CLI process and in every spawned
pool worker) that makes the align stage raise ``ZeroDivisionError``.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from collections.abc import Callable
from pathlib import Path

import pytest
from _run_helpers import ANNOTATE, PIPELINE, cli_env
from conftest import ROOT

BUG = """
import annotator.stages.align as _align

def _buggy(*_a, **_k):
    return 1 / 0

_align.run = _buggy
"""


def annotate_with_bug(tmp_path: Path, *args: str | Path) -> subprocess.CompletedProcess[str]:
    site = tmp_path / "site"
    site.mkdir(exist_ok=True)
    (site / "sitecustomize.py").write_text(BUG)
    env = cli_env()
    env["PYTHONPATH"] = os.pathsep.join([str(site), env["PYTHONPATH"]])
    return subprocess.run([str(ANNOTATE), *map(str, args)], cwd=ROOT, env=env, text=True, capture_output=True,
                          timeout=600, check=False)


@pytest.fixture
def work(staged_work: Callable[..., Path], tmp_path: Path) -> Path:
    w = tmp_path / "W"
    shutil.copytree(staged_work("ingest"), w)
    for stage in ("align", "graph", "cot"):  # the shared staged folder may hold later stages: drop them
        for d in (w / "episodes").glob(f"*/{stage}"):
            shutil.rmtree(d)
    return w


def test_a_stage_bug_is_exit_1_in_the_single_stage(work: Path, tmp_path: Path) -> None:
    res = annotate_with_bug(tmp_path, "align", "--work", work)
    assert res.returncode == 1, res.stdout + res.stderr
    assert "ZeroDivisionError" in res.stderr and "Traceback" in res.stderr


@pytest.mark.parametrize("workers", ["1", "2"])
def test_a_stage_bug_is_exit_1_in_run_too(workers: str, work: Path, tmp_path: Path,
                                          sim_log: Callable[..., Path]) -> None:
    res = annotate_with_bug(tmp_path, "run", sim_log(), "--pipeline", PIPELINE, "--work", work,
                            "--out", tmp_path / "S", "--workers", workers)
    assert res.returncode == 1, res.stdout + res.stderr
    (failed,) = [ln for ln in res.stdout.splitlines() if "FAILED" in ln]
    assert "internal error (a bug) in stage align: ZeroDivisionError" in failed
    log = next((work / "logs").glob("*.align.log")).read_text()
    assert "Traceback" in log and "ZeroDivisionError" in log


def test_a_run_whose_episode_failed_on_its_input_exits_2(work: Path, tmp_path: Path,
                                                         sim_log: Callable[..., Path]) -> None:
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    env = cli_env()
    res = subprocess.run([str(ANNOTATE), "run", str(sim_log()), str(empty), "--pipeline", str(PIPELINE), "--work",
                          str(work), "--out", str(tmp_path / "S"), "--workers", "1"],
                         cwd=ROOT, env=env, text=True, capture_output=True, timeout=600, check=False)
    assert res.returncode == 2, res.stdout + res.stderr
    assert "FAILED empty: " in res.stdout and "empty file" in res.stdout
    assert (tmp_path / "S" / "meta" / "info.json").is_file()  # the complete episode is sharded
