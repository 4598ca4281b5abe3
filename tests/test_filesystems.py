"""Filesystems as users have them: ``--out`` a mount point (a Docker volume), read-only, full (ENOSPC),
a file where a folder is expected, symlink loops. Each: one line naming the path and what to do, exit
2, and no hidden temporary left behind (a mount point: its contents replaced, it stays mounted).

Mounts (bind, tmpfs) need root; without it those tests are skipped, saying so. ENOSPC is tested both
on a tiny tmpfs (root) and with an injected ``OSError(ENOSPC)`` (anywhere).
"""

from __future__ import annotations

import errno
import os
import shutil
import subprocess
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from _run_helpers import PIPELINE, annotate, error_line

from annotator import cli
from annotator.workdir import is_mount_point


def _mount(*args: str) -> None:
    if os.geteuid() != 0:
        pytest.skip("mounting (bind, tmpfs) needs root: the mount-point cases run where the tests run as root")
    res = subprocess.run(["mount", *args], capture_output=True, text=True, check=False)
    if res.returncode != 0:
        pytest.skip(f"mount {' '.join(args)} failed here ({res.stderr.strip()}): no CAP_SYS_ADMIN")


@pytest.fixture
def mounted() -> Iterator[Callable[..., Path]]:
    points: list[Path] = []

    def make(point: Path, *args: str) -> Path:
        point.mkdir(parents=True, exist_ok=True)
        _mount(*args, str(point))
        points.append(point)
        return point

    yield make
    for p in reversed(points):
        subprocess.run(["umount", "-l", str(p)], check=False)


@pytest.fixture
def work(staged_work: Callable[..., Path], tmp_path: Path) -> Path:
    w = tmp_path / "W"
    shutil.copytree(staged_work("cot"), w)
    return w


def hidden(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith(".")) if folder.is_dir() else []


def test_out_that_is_a_mount_point_gets_its_contents_replaced(work: Path, tmp_path: Path,
                                                              mounted: Callable[..., Path]) -> None:
    src = tmp_path / "volume"
    src.mkdir()
    (src / "old-file.txt").write_text("from before")
    out = mounted(tmp_path / "S", "--bind", str(src))
    assert is_mount_point(out)
    line = error_line(annotate("shard", "--work", work, "--out", out))  # a user's files are never replaced
    assert f"{out}: exists and is not a shard folder" in line
    assert sorted(p.name for p in out.iterdir()) == ["old-file.txt"]
    (src / "old-file.txt").unlink()
    for _ in range(2):  # the first write and a rewrite over it
        res = annotate("shard", "--work", work, "--out", out)
        assert res.returncode == 0, res.stderr
        assert is_mount_point(out)
        assert sorted(p.name for p in out.iterdir()) == ["data", "meta"]
        assert hidden(tmp_path) == [] and hidden(out) == []
    assert (src / "meta" / "info.json").is_file()  # written through the mount
    assert annotate("validate", out).returncode == 0


def test_full_disk_on_a_tiny_tmpfs(work: Path, tmp_path: Path, mounted: Callable[..., Path]) -> None:
    disk = mounted(tmp_path / "tiny", "-t", "tmpfs", "-o", "size=256k", "tmpfs")
    line = error_line(annotate("shard", "--work", work, "--out", disk / "S"))
    assert "No space left on device" in line and "free space or choose a folder on another disk" in line, line
    assert sorted(p.name for p in disk.iterdir()) == []  # no hidden temporary left on the full disk


def test_read_only_out_is_refused_before_the_run(work: Path, tmp_path: Path, mounted: Callable[..., Path],
                                                 sim_log: Callable[..., Path]) -> None:
    ro = mounted(tmp_path / "ro", "-t", "tmpfs", "-o", "size=1m,ro", "tmpfs")
    line = error_line(annotate("run", sim_log(), "--pipeline", PIPELINE, "--work", tmp_path / "W2", "--out", ro / "S"))
    assert f"--out {ro / 'S'}: {ro} is not writable" in line, line
    assert not (tmp_path / "W2" / "episodes").exists()  # refused before any work
    line = error_line(annotate("shard", "--work", work, "--out", ro / "S"))
    assert "Read-only file system" in line and str(ro) in line, line
    for args in (("run", sim_log(), "--pipeline", PIPELINE, "--work", ro / "W", "--out", tmp_path / "S3"),
                 ("ingest", sim_log(), "--pipeline", PIPELINE, "--work", ro / "W")):
        line = error_line(annotate(*args))
        assert f"{ro / 'W'}: Read-only file system: the filesystem is read-only; choose a writable folder" in line
    assert not (tmp_path / "S3").exists()


def test_injected_enospc_in_a_single_stage_and_in_run(work: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                      capsys: pytest.CaptureFixture[str],
                                                      sim_log: Callable[..., Path]) -> None:
    """A full disk while a stage writes: exit 2 with one line under ``annotate cot`` and under
    ``annotate run`` (which records it as the episode's failure, not as a bug: exit 2, not 1)."""
    import pyarrow.parquet as pq

    where = str(work / "episodes" / "x.parquet")

    def full(*_a: object, **_k: object) -> None:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), where)

    monkeypatch.setattr(pq, "write_table", full)
    monkeypatch.setattr(pq.ParquetWriter, "write_table", full)
    code = run_main(monkeypatch, "cot", "--work", str(work), "--force")
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert code == 2 and len(err) == 1, err
    assert err[0] == f"error: {where}: No space left on device: the disk is full; free space or choose a folder on another disk"
    (ep,) = (work / "episodes").iterdir()
    assert hidden(ep) == [] and (ep / "cot").is_dir()  # the old output stays, no temporary
    shutil.rmtree(ep / "cot")
    code = run_main(monkeypatch, "run", str(sim_log()), "--pipeline", str(PIPELINE), "--work", str(work),
                    "--out", str(tmp_path / "S"), "--workers", "1")
    out = capsys.readouterr().out
    assert code == 2, out
    assert "FAILED" in out and "No space left on device" in out and "a bug" not in out, out
    reason = (work / "status" / f"{ep.name}.cot.failed.json").read_text()
    assert "No space left on device" in reason
    assert hidden(ep) == [] and not (tmp_path / "S").exists() and hidden(tmp_path) == []


def run_main(monkeypatch: pytest.MonkeyPatch, *args: str) -> int:
    monkeypatch.setattr("sys.argv", ["annotate", *args])
    with pytest.raises(SystemExit) as ex:
        cli.main()
    return int(ex.value.code or 0)


@pytest.mark.parametrize("verb", ["sim", "run", "shard"])
def test_out_that_is_a_file(verb: str, work: Path, tmp_path: Path, sim_log: Callable[..., Path]) -> None:
    f = tmp_path / "out.txt"
    f.write_text("a file")
    args = {"sim": ("sim", "--seconds", "1", "--out", f),
            "run": ("run", sim_log(), "--pipeline", PIPELINE, "--work", tmp_path / "W2", "--out", f),
            "shard": ("shard", "--work", work, "--out", f)}[verb]
    line = error_line(annotate(*args))
    assert f"--out {f}: is a file, not a folder" in line, line
    assert f.read_text() == "a file" and not (tmp_path / "W2" / "episodes").exists()


def test_symlink_loops(work: Path, tmp_path: Path) -> None:
    loop = tmp_path / "loop"
    loop.symlink_to(loop)
    line = error_line(annotate("shard", "--work", work, "--out", loop))
    assert f"--out {loop}: Too many levels of symbolic links; fix or remove the link" in line, line
    line = error_line(annotate("align", "--work", loop))
    assert str(loop) in line, line


def test_out_that_overlaps_the_work_folder_is_refused_before_the_run(work: Path, sim_log: Callable[..., Path]) -> None:
    before = sorted(str(p) for p in work.rglob("*"))
    for out in (work, work / "shards", work.parent):
        line = error_line(annotate("run", sim_log(), "--pipeline", PIPELINE, "--work", work, "--out", out))
        assert f"--out {out}: is, or overlaps, the work folder" in line, line
    assert sorted(str(p) for p in work.rglob("*")) == before
