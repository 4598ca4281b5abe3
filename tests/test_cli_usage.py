"""The CLI contract for usage errors, on the installed console script: a click-style message of at most
3 lines (usage, hint, ``Error: ...``), no traceback, exit 2, nothing written.

typer >= 0.29 parses with its own bundled click (``typer._click``), whose exceptions are not the click
package's; ``cli.main`` handles both kinds (the in-process tests raise each kind).
"""

from __future__ import annotations

import importlib
import importlib.util
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

from annotator import cli
from tests.conftest import ROOT

ANNOTATE = Path(sys.executable).with_name("annotate")

USAGE_ERRORS = [
    # (arguments, what the Error line names)
    (["run", "x.mcap", "--pipeline", "P.toml"], "Missing option '--work'"),
    (
        ["run", "x.mcap", "--pipeline", "P.toml", "--work", "w", "--out"],
        "Option '--out' requires an argument",
    ),
    (
        ["run", "x.mcap", "--pipeline", "P.toml", "--work", "w", "--out", "o", "--bogus"],
        "No such option: --bogus",
    ),
    (["frobnicate", "--work", "w"], "No such command 'frobnicate'"),
    (
        ["run", "x.mcap", "--pipeline", "P.toml", "--work", "w", "--out", "o", "--workers", "abc"],
        "'--workers'",
    ),
    (["run", "--pipeline", "P.toml", "--work", "w", "--out", "o"], "Missing argument"),
    (["align"], "Missing option '--work'"),
    (["validate"], "Missing argument 'shards'"),
    (["--bogus"], "No such option: --bogus"),
]


def annotate(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    assert ANNOTATE.is_file(), f"{ANNOTATE}: the console script is not installed (pip install -e .)"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "MUJOCO_GL": "egl"}
    return subprocess.run(
        [str(ANNOTATE), *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=120
    )


def assert_usage_error(stderr: str, names: str) -> None:
    lines = stderr.strip().splitlines()
    assert "Traceback" not in stderr, stderr
    assert 1 <= len(lines) <= 3, stderr
    assert lines[-1].startswith("Error: ") and names in lines[-1], stderr
    if len(lines) > 1:
        assert lines[0].startswith("Usage: annotate"), stderr


@pytest.mark.parametrize(("args", "names"), USAGE_ERRORS, ids=[" ".join(a) for a, _ in USAGE_ERRORS])
def test_usage_error_on_the_console_script(args: list[str], names: str, tmp_path: Path) -> None:
    res = annotate(*args, cwd=tmp_path)
    assert res.returncode == 2, (res.returncode, res.stdout, res.stderr)
    assert_usage_error(res.stderr, names)
    assert res.stdout == ""
    assert list(tmp_path.iterdir()) == []  # nothing written


def test_help_and_a_user_error_keep_their_exit_codes(tmp_path: Path) -> None:
    res = annotate("run", "--help", cwd=tmp_path)
    assert res.returncode == 0 and "--executor" in res.stdout, res.stderr
    res = annotate("ingest", "x.mcap", "--pipeline", "nope.toml", "--work", "w", cwd=tmp_path)  # bad input
    assert res.returncode == 2, (res.returncode, res.stderr)
    assert res.stderr == "error: nope.toml: pipeline file not found\n"


def _clicks() -> list[tuple[str, ModuleType, Callable[[], Any]]]:
    """(name, exceptions module, a context of 'annotate run') for typer's bundled click (typer >= 0.29)
    and for the click package (what older typers raise)."""
    found: list[tuple[str, ModuleType, Callable[[], Any]]] = []
    if importlib.util.find_spec("typer._click") is not None:
        import typer.main

        def typer_ctx() -> Any:
            run = typer.main.get_command(cli.app).get_command(None, "run")  # type: ignore[attr-defined]
            return importlib.import_module("typer._click.core").Context(run, info_name="annotate run")

        found.append(("typer._click", importlib.import_module("typer._click.exceptions"), typer_ctx))
    import click

    found.append(
        ("click", click.exceptions, lambda: click.Context(click.Command("run"), info_name="annotate run"))
    )
    return found


@pytest.mark.parametrize(("name", "exc", "make_ctx"), _clicks(), ids=[c[0] for c in _clicks()])
def test_main_handles_the_usage_errors_of_either_click(
    name: str,
    exc: ModuleType,
    make_ctx: Callable[[], Any],
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """The bundled click (typer >= 0.29) and the click package (older typers) both give exit 2."""
    ctx = make_ctx()

    def bad_usage(**_: object) -> None:
        raise exc.BadParameter("'abc' is not a valid integer.", ctx=ctx, param_hint="'--workers'")

    monkeypatch.setattr(cli, "app", bad_usage)
    monkeypatch.setattr(sys, "argv", ["annotate", "run", "--workers", "abc"])
    with pytest.raises(SystemExit) as exit_info:
        cli.main()
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert_usage_error(err, "Invalid value for '--workers': 'abc' is not a valid integer.")
    usage, hint = err.splitlines()[:2]
    assert (
        usage.startswith("Usage: annotate run [OPTIONS]") and hint == "Try 'annotate run --help' for help."
    ), err


def test_a_bug_is_still_a_traceback_and_exit_1(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    def bug(**_: object) -> None:
        raise ZeroDivisionError("a bug")

    monkeypatch.setattr(cli, "app", bug)
    with pytest.raises(SystemExit) as exit_info:
        cli.main()
    assert exit_info.value.code == 1
    assert "Traceback" in capsys.readouterr().err
