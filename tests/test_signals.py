"""Signals: SIGKILL and SIGTERM of the ``annotate run`` driver take its pool workers down within
seconds; SIGINT (Ctrl-C, to the whole process group as a terminal sends it) prints one line, exits
130 and records nothing as failed. Processes are counted in /proc (no psutil needed)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from _run_helpers import PIPELINE, start_annotate

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="counts processes in /proc")


def _stat(pid: int) -> list[str] | None:
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return text.rsplit(")", 1)[1].split()  # state, ppid, ...


def alive(pid: int) -> bool:
    st = _stat(pid)
    return st is not None and st[0] not in ("Z", "X")


def children(pid: int) -> set[int]:
    out = set()
    for d in os.listdir("/proc"):
        if d.isdigit():
            st = _stat(int(d))
            if st is not None and int(st[1]) == pid and st[0] not in ("Z", "X"):
                out.add(int(d))
    return out


def started_run(tmp_path: Path, logs: list[Path], workers: int = 2) -> tuple[subprocess.Popen[str], set[int]]:
    """``annotate run`` on fresh logs, once its pool workers are busy (a stage has started writing)."""
    proc = start_annotate("run", *logs, "--pipeline", PIPELINE, "--work", tmp_path / "W", "--out",
                          tmp_path / "S", "--workers", str(workers))
    t0 = time.monotonic()
    while True:
        kids = children(proc.pid)
        busy = list((tmp_path / "W" / "episodes").glob("*/.ingest.tmp-*"))
        if len(kids) >= workers and busy:
            return proc, kids
        if proc.poll() is not None or time.monotonic() - t0 > 120:
            proc.kill()
            raise AssertionError(f"the run did not get busy: {proc.communicate()[0]}")
        time.sleep(0.05)


def gone_within(pids: set[int], seconds: float) -> set[int]:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        left = {p for p in pids if alive(p)}
        if not left:
            return set()
        time.sleep(0.05)
    return {p for p in pids if alive(p)}


@pytest.fixture
def logs(sim_log: Callable[..., Path]) -> list[Path]:
    return [sim_log(), sim_log(variant=2)]


def test_sigkill_of_the_driver_takes_the_workers_down(logs: list[Path], tmp_path: Path) -> None:
    proc, workers = started_run(tmp_path, logs)
    assert len(workers) >= 2
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    left = gone_within(workers, 5.0)
    assert not left, f"workers alive 5 s after SIGKILL of the driver: {left}"
    assert not list((tmp_path / "W" / "status").glob("*.failed.json"))
    # the lock went with the driver: a rerun proceeds (and removes the killed workers' temporaries)
    rerun = start_annotate("status", "--work", tmp_path / "W")
    assert rerun.wait(60) == 0


def test_sigterm_stops_the_run_and_its_workers(logs: list[Path], tmp_path: Path) -> None:
    proc, workers = started_run(tmp_path, logs)
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 128 + signal.SIGTERM, out
    lines = [ln for ln in out.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("interrupted: annotate run stopped by SIGTERM"), out
    assert not gone_within(workers, 5.0)
    assert not list((tmp_path / "W" / "status").glob("*.failed.json"))
    assert not list((tmp_path / "W").rglob(".*tmp-*")), "a stopped worker left its temporary folder"
    assert not (tmp_path / "S").exists() and not list(tmp_path.glob(".S.*"))
    assert (tmp_path / "W" / "annotate.lock").read_text() == ""


def test_ctrl_c_prints_one_line_exits_130_and_records_nothing(logs: list[Path], tmp_path: Path) -> None:
    proc, workers = started_run(tmp_path, logs)
    os.killpg(proc.pid, signal.SIGINT)  # what a terminal's Ctrl-C does: the driver and its workers
    out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 130, out
    lines = [ln for ln in out.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("interrupted: annotate run stopped by SIGINT"), out
    assert "Traceback" not in out and "partially initialized" not in out
    assert not gone_within(workers, 5.0)
    assert not list((tmp_path / "W" / "status").glob("*.failed.json"))
    logs_dir = tmp_path / "W" / "logs"
    assert not [p for p in logs_dir.glob("*.log") if "error" in p.read_text()] if logs_dir.is_dir() else True
