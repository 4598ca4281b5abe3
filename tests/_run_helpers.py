"""Shared set-up of tests/test_run.py and tests/test_crash.py: a two-episode work folder made from the
cached staged fixtures (so no test has to redo the expensive graph stage), and shard comparison."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

from conftest import ROOT, pipeline_for

PIPELINE = pipeline_for("food_preparation")


def two_episode_template(
    staged_work: Callable[..., Path], sim_log: Callable[..., Path], root: Path
) -> tuple[Path, tuple[Path, Path]]:
    """A work folder with episode v1 (complete up to cot) and v2 (complete up to graph), and their logs.

    Made by copying the session's staged work folders (their markers stay valid: same logs, same
    pipeline). Treat it as read-only: ``copy_work`` it.
    """
    w1, w2 = staged_work("cot"), staged_work("graph", variant=2)
    logs = (sim_log(), sim_log(variant=2))
    work = root / "template"
    shutil.copytree(w1, work)
    for ep in (w2 / "episodes").iterdir():
        shutil.copytree(ep, work / "episodes" / ep.name)
    # the staged folders may hold other stages' leftovers of other tests: keep only what we promise
    shutil.rmtree(work / "episodes" / (logs[1].stem) / "cot", ignore_errors=True)
    return work, logs


def copy_work(template: Path, dst: Path, drop: tuple[tuple[str, str], ...] = ()) -> Path:
    """A private copy of ``template`` without the (episode, stage) folders in ``drop``."""
    shutil.copytree(template, dst)
    for ep, stage in drop:
        shutil.rmtree(dst / "episodes" / ep / stage)
    return dst


def tree_bytes(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` (relative path -> bytes)."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def start_python(code: str, *args: str | Path) -> subprocess.Popen[str]:
    env = {**os.environ, "MUJOCO_GL": "egl", "PYTHONPATH": str(ROOT / "tests")}
    return subprocess.Popen(
        [sys.executable, "-c", code, *map(str, args)],
        cwd=ROOT,
        env=env,
        text=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )


def wait_for(path: Path, proc: subprocess.Popen[str], timeout_s: float = 120.0) -> None:
    """Wait until ``path`` exists (the child reached the point to be killed at)."""
    t0 = time.monotonic()
    while not path.exists():
        if proc.poll() is not None:
            out = proc.stdout.read() if proc.stdout else ""
            raise AssertionError(f"the child exited ({proc.returncode}) before {path} appeared:\n{out}")
        if time.monotonic() - t0 > timeout_s:
            proc.kill()
            raise AssertionError(f"{path} did not appear within {timeout_s} s")
        time.sleep(0.02)


# The installed console script (the contract users call); the checkout's package first on the path.
ANNOTATE = Path(sys.executable).with_name("annotate")


def cli_env() -> dict[str, str]:
    path = os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return {**os.environ, "MUJOCO_GL": "egl", "PYTHONPATH": path}


def annotate(*args: str | Path, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    """Run ``annotate ARGS`` (the console script) to completion."""
    return subprocess.run([str(ANNOTATE), *map(str, args)], cwd=ROOT, env=cli_env(), text=True,
                          capture_output=True, timeout=timeout, check=False)


def start_annotate(*args: str | Path) -> subprocess.Popen[str]:
    """Start ``annotate ARGS`` in its own process group (stdout and stderr together)."""
    return subprocess.Popen([str(ANNOTATE), *map(str, args)], cwd=ROOT, env=cli_env(), text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)


def error_line(res: subprocess.CompletedProcess[str], code: int = 2) -> str:
    """The one stderr line of a refused command (exit ``code``, no traceback)."""
    assert res.returncode == code, (res.returncode, res.stdout, res.stderr)
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    return lines[0]
