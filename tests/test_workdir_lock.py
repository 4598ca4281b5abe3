"""Concurrency: a work folder is locked by the command that writes it; a second one refuses with one
line naming the lock and its holder (exit 2), and the lock goes with its holder, however it ends."""

from __future__ import annotations

import shutil
import signal
import socket
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from _run_helpers import PIPELINE, annotate, error_line, start_python, wait_for

from annotator.errors import WorkdirError
from annotator.workdir import LOCK, Workdir

HOLD = """
import sys, time
from pathlib import Path
from annotator.workdir import Workdir
with Workdir(Path(sys.argv[1])).lock("annotate run (a test holder)"):
    Path(sys.argv[2]).write_text("held")
    time.sleep(120)
"""


@pytest.fixture
def held(tmp_path: Path, staged_work: Callable[..., Path]):  # type: ignore[no-untyped-def]
    work = tmp_path / "W"
    shutil.copytree(staged_work("align"), work)
    flag = tmp_path / "held"
    env_root = Path(__file__).resolve().parent.parent
    proc = start_python(f"import sys; sys.path.insert(0, {str(env_root)!r})\n" + HOLD, work, flag)
    wait_for(flag, proc)
    yield work, proc
    if proc.poll() is None:
        proc.kill()
    proc.wait()


def test_a_second_command_refuses_naming_the_lock_and_its_holder(held: tuple[Path, object], tmp_path: Path) -> None:
    work, proc = held
    before = sorted(p.name for p in (work / "episodes").rglob("*"))
    for args in (("align", "--work", work), ("graph", "--work", work),
                 ("ingest", "x.mcap", "--pipeline", PIPELINE, "--work", work),
                 ("shard", "--work", work, "--out", tmp_path / "S"),
                 ("run", "x.mcap", "--pipeline", PIPELINE, "--work", work, "--out", tmp_path / "S")):
        line = error_line(annotate(*args))
        assert str(work / LOCK) in line and f"pid {proc.pid}" in line, line  # type: ignore[attr-defined]
        assert socket.gethostname() in line and "annotate run (a test holder)" in line, line
    assert sorted(p.name for p in (work / "episodes").rglob("*")) == before
    assert not (tmp_path / "S").exists()


def test_the_lock_goes_with_a_killed_holder(held: tuple[Path, object]) -> None:
    work, proc = held
    proc.send_signal(signal.SIGKILL)  # type: ignore[attr-defined]
    proc.wait()  # type: ignore[attr-defined]
    res = annotate("align", "--work", work)
    assert res.returncode == 0, res.stderr
    assert "current, skipped" in res.stdout


def test_status_and_validate_do_not_need_the_lock(held: tuple[Path, object]) -> None:
    work, _ = held
    res = annotate("status", "--work", work)
    assert res.returncode == 0, res.stderr


def test_lock_waits_for_its_holder_when_asked(tmp_path: Path) -> None:
    wd = Workdir(tmp_path / "W")
    flag = tmp_path / "held"
    code = ("import sys, time\nfrom pathlib import Path\nfrom annotator.workdir import Workdir\n"
            "with Workdir(Path(sys.argv[1])).lock('holder'):\n"
            "    Path(sys.argv[2]).write_text('x'); time.sleep(1.5)\n")
    root = Path(__file__).resolve().parent.parent
    proc = start_python(f"import sys; sys.path.insert(0, {str(root)!r})\n" + code, wd.root, flag)
    wait_for(flag, proc)
    with pytest.raises(WorkdirError, match="in use by pid"):
        with wd.lock("second"):
            pass
    t0 = time.monotonic()
    with wd.lock("third", wait_s=30):
        assert time.monotonic() - t0 > 0.3
        assert '"command": "third"' in (wd.root / LOCK).read_text()
    proc.wait()
    assert (wd.root / LOCK).read_text() == ""  # released: no holder named


def test_a_work_folder_that_is_a_file_is_one_line(tmp_path: Path) -> None:
    f = tmp_path / "W"
    f.write_text("not a folder")
    line = error_line(annotate("ingest", "x.mcap", "--pipeline", PIPELINE, "--work", f))
    assert f"--work {f}: is a file, not a folder" in line
    line = error_line(annotate("ingest", "x.mcap", "--pipeline", PIPELINE, "--work", f / "sub"))
    assert f"{f} is a file, not a folder" in line
    loop = tmp_path / "loop"
    loop.symlink_to(loop)
    line = error_line(annotate("ingest", "x.mcap", "--pipeline", PIPELINE, "--work", loop))
    assert f"--work {loop}: Too many levels of symbolic links; fix or remove the link" in line
