"""A run killed with SIGKILL in the middle of a shard write, then rerun: the shards are byte-identical to
an uninterrupted run's, nothing that looks complete is ever left half-written, and no temporary
folder survives the rerun.

The kill is made deterministic by the child itself: it runs `run_pipeline` with a ParquetWriter that,
after writing the first row group of a shard file, signals the test (a file) and waits to be killed.
"""

from __future__ import annotations

import signal
from collections.abc import Callable
from pathlib import Path

import pytest
from _run_helpers import PIPELINE, copy_work, start_python, tree_bytes, two_episode_template, wait_for

from annotator.config import load_pipeline
from annotator.driver import RunOptions, run_pipeline
from annotator.validate import validate_shards

KILLED_IN_SHARD_WRITE = """
import sys, time
from pathlib import Path
import pyarrow.parquet as pq
from annotator.config import load_pipeline
from annotator.driver import RunOptions, run_pipeline

work, out, signal_file, *logs = sys.argv[1:]

class KilledMidWrite(pq.ParquetWriter):
    def __init__(self, where, *args, **kwargs):
        super().__init__(where, *args, **kwargs)
        self.path = str(where)

    def write_table(self, table, row_group_size=None):
        super().write_table(table, row_group_size=row_group_size)
        if "shard-" in Path(self.path).name:
            Path(signal_file + ".part").write_text(self.path)
            Path(signal_file + ".part").rename(signal_file)  # whole, never seen empty
            time.sleep(600)

pq.ParquetWriter = KilledMidWrite
run_pipeline(RunOptions(logs=tuple(map(Path, logs)), work=Path(work), out=Path(out), workers=1),
             load_pipeline("pipelines/sim_food_preparation.toml"))
"""


@pytest.fixture(scope="module")
def template(
    staged_work: Callable[..., Path], sim_log: Callable[..., Path], tmp_path_factory: pytest.TempPathFactory
) -> tuple[Path, tuple[Path, Path]]:
    return two_episode_template(staged_work, sim_log, tmp_path_factory.mktemp("crash"))


def _kill_in_shard_write(work: Path, out: Path, logs: tuple[Path, ...], sig: Path) -> Path:
    proc = start_python(KILLED_IN_SHARD_WRITE, work, out, sig, *logs)
    try:
        wait_for(sig, proc)
        proc.send_signal(signal.SIGKILL)
        assert proc.wait(timeout=30) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
    partial = Path(sig.read_text())
    assert partial.is_file()
    return partial


def _run(logs: tuple[Path, ...], work: Path, out: Path):  # type: ignore[no-untyped-def]
    return run_pipeline(RunOptions(logs=logs, work=work, out=out, workers=1), load_pipeline(PIPELINE))


def test_sigkill_mid_shard_write_then_rerun_is_byte_identical(
    template: tuple[Path, tuple[Path, Path]], tmp_path: Path
) -> None:
    tpl, logs = template
    reference = _run(logs, copy_work(tpl, tmp_path / "W0"), tmp_path / "S0")
    assert reference.ok, reference.render()
    want = tree_bytes(tmp_path / "S0")

    work, out = copy_work(tpl, tmp_path / "W"), tmp_path / "S"
    partial = _kill_in_shard_write(work, out, logs, tmp_path / "sig1")
    # killed while writing the first shard: no shard folder at all, only the hidden temporary one
    assert not out.exists()
    assert partial.parent.parent.name.startswith(".S.tmp-")
    assert (work / "episodes" / logs[1].stem / "cot" / "DONE.json").is_file()  # the episodes had finished

    res = _run(logs, work, out)
    assert res.ok, res.render()
    assert all(c == {"done": 0, "skipped": 2, "failed": 0} for c in res.counts().values())  # nothing redone
    assert tree_bytes(out) == want
    assert not partial.parent.parent.exists()  # the killed run's temporary folder is gone
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".S")) == []

    # killed again while *rebuilding* over a complete folder: the complete one stays as it was
    partial = _kill_in_shard_write(work, out, logs, tmp_path / "sig2")
    assert tree_bytes(out) == want and validate_shards(out).ok
    assert _run(logs, work, out).ok
    assert tree_bytes(out) == want
    assert not partial.parent.parent.exists()
