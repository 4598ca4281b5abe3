"""Payload bytes move once: ingest indexes the colour (and non-graph depth) messages, the shard stage
reads them from the log. The shards equal those of the copying path (every payload stored at ingest,
what ingest did before) byte for byte, for the sample episode and the three log formats; a log deleted
or changed after ingest fails the shard stage with one line naming it, and leaves no shards."""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import ROOT, pipeline_for

from annotator import artifacts
from annotator.config import load_pipeline
from annotator.errors import LogError
from annotator.shards.builder import build_shards
from annotator.sources import payloads
from annotator.stages import ingest
from annotator.stages.ingest import ingest_logs
from annotator.stages.runner import EPISODE_STAGES, run_stage
from annotator.workdir import Workdir

HEAD_RGB = "/head/color/image_raw/compressed"


def _digests(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def _stage(log: Path, work_root: Path) -> tuple[Workdir, str]:
    cfg = load_pipeline(pipeline_for("food_preparation"))
    work = Workdir(work_root)
    ((episode, _),) = list(ingest_logs([log], cfg, work))
    for s in EPISODE_STAGES:
        run_stage(s, episode, cfg, work)
    return work, episode


def _shards(log: Path, root: Path, copying: bool, monkeypatch: pytest.MonkeyPatch) -> Path:
    with monkeypatch.context() as m:
        if copying:  # the copying path: ingest stores every payload, the shard stage copies them
            m.setattr(ingest, "payload_policy", lambda cfg, stream: (True, False))
        work, episode = _stage(log, root / "work")
        streams = work.stage_dir(episode, "ingest") / "streams"
        rgb = pq.read_table(streams / "head.rgb.parquet", columns=["data", "size"])
        depth = pq.read_table(streams / "head.depth.parquet", columns=["data"])
        wrist = pq.read_table(streams / "left_wrist.depth.parquet", columns=["data"])
        assert depth.column("data").null_count == 0  # the graph camera's depth: always stored
        if copying:
            assert rgb.column("data").null_count == 0
        else:  # an index of the log: no payload, its size
            assert rgb.column("data").null_count == rgb.num_rows
            assert wrist.column("data").null_count == wrist.num_rows
            assert np.all(rgb.column("size").to_numpy() > 0)
        cfg = load_pipeline(pipeline_for("food_preparation"))
        build_shards(work, cfg, [episode], root / "shards")
    return root / "shards"


@pytest.mark.parametrize("fmt", ["sample", "mcap", "rosbag1", "rosbag2"])
def test_shards_from_the_log_equal_the_copying_path(
    fmt: str, sim_log: Callable[..., Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    if fmt == "sample":
        (log,) = sorted((ROOT / "sample_data" / "episodes").glob("*.mcap"))
    else:
        log = sim_log(fmt=fmt)
    from_log = _digests(_shards(log, tmp_path / "index", False, monkeypatch))
    copied = _digests(_shards(log, tmp_path / "copy", True, monkeypatch))
    assert from_log == copied
    assert "data/shard-00000.parquet" in from_log


def test_payloads_read_in_any_order_equal_the_stored_ones(
    sim_log: Callable[..., Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """LogPayloads serves rows in log order from one pass, and rows asked for again or out of order alone."""
    log = sim_log(fmt="rosbag1")
    with monkeypatch.context() as m:
        m.setattr(ingest, "payload_policy", lambda cfg, stream: (True, False))
        work, ep = _stage(log, tmp_path / "copy")
    table = pq.read_table(work.stage_dir(ep, "ingest") / "streams" / "head.rgb.parquet")
    ix = payloads.StreamIndex.read(work.stage_dir(ep, "ingest") / "streams" / "head.rgb.parquet", "head.rgb",
                                   HEAD_RGB)
    n = table.num_rows
    order = [0, 1, 1, 5, 3, n - 1, 2]
    with payloads.LogPayloads(log, [ix], {"head.rgb": np.arange(n)}) as lp:
        for r in order:
            assert lp.get("head.rgb", r).tobytes() == table.column("data")[r].as_py()
        assert len(lp._kept) <= n  # noqa: SLF001 - bounded by what was met


def _shard_cli(work: Path, out: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "annotator.cli", "shard", "-w", str(work), "-o", str(out)],
        cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True, text=True, timeout=300,
    )


@pytest.mark.parametrize("change", ["deleted", "moved", "replaced"])
def test_a_log_gone_or_changed_after_ingest_fails_the_shard_stage(
    change: str, sim_log: Callable[..., Path], tmp_path: Path
) -> None:
    log = tmp_path / "logs" / "ep.mcap"
    log.parent.mkdir()
    shutil.copyfile(sim_log(), log)
    _stage(log, tmp_path / "work")
    if change == "deleted":
        log.unlink()
    elif change == "moved":
        log.rename(tmp_path / "elsewhere.mcap")
    else:  # another recording under the same name
        shutil.copyfile(sim_log(seed=1, seconds=4.0), log)
    out = tmp_path / "shards"
    res = _shard_cli(tmp_path / "work", out)
    assert res.returncode == 2, res.stdout + res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and str(log) in lines[0], res.stderr
    assert ("changed since ingest" if change == "replaced" else "moved or deleted") in lines[0]
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".shards")]


def test_a_message_changed_in_place_is_caught_when_read(sim_log: Callable[..., Path], tmp_path: Path) -> None:
    """The same size and the same first and last MiB, but a message's stamp differs from its index row."""
    log = sim_log()
    work, ep = _stage(log, tmp_path / "work")
    ingest_dir = work.stage_dir(ep, "ingest")
    cfg = load_pipeline(pipeline_for("food_preparation"))
    path = ingest_dir / "streams" / "head.rgb.parquet"
    ix = payloads.StreamIndex.read(path, "head.rgb", HEAD_RGB)
    bad = payloads.StreamIndex(ix.stream, ix.topic, ix.log_time_ns, ix.log_seq, ix.stamp_ns + 1, ix.size, path)
    with payloads.LogPayloads(log, [bad]) as lp, pytest.raises(LogError, match="changed since ingest"):
        lp.get("head.rgb", 0)
    with artifacts.open_log_payloads(ingest_dir, cfg, {"head.rgb": np.arange(3)}) as lp:
        assert lp.get("head.rgb", 2).size == ix.size[2]


def test_a_moved_log_given_at_its_new_path_is_followed(sim_log: Callable[..., Path], tmp_path: Path) -> None:
    """`annotate run` on a log moved since the last run: every stage stays current, the shards read the
    images from the new place and equal the first run's."""
    from annotator.driver import RunOptions, run_pipeline

    cfg = load_pipeline(pipeline_for("food_preparation"))
    log = tmp_path / "a" / "ep.mcap"
    log.parent.mkdir()
    shutil.copyfile(sim_log(), log)
    first = run_pipeline(RunOptions(logs=(log,), work=tmp_path / "work", out=tmp_path / "s1", workers=1), cfg)
    assert first.ok, first.render()
    moved = tmp_path / "b" / "ep.mcap"
    moved.parent.mkdir()
    log.rename(moved)
    again = run_pipeline(RunOptions(logs=(moved,), work=tmp_path / "work", out=tmp_path / "s2", workers=1), cfg)
    assert again.ok, again.render()
    assert {s: c["done"] for s, c in again.counts().items()} == {s: 0 for s in again.counts()}
    assert _digests(tmp_path / "s2")["data/shard-00000.parquet"] == _digests(tmp_path / "s1")["data/shard-00000.parquet"]
