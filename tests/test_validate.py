"""``annotate validate`` passes clean shards and catches each kind of damage (one test each)."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from _synthetic import make_work
from typer.testing import CliRunner

from annotator import schemas
from annotator.cli import app
from annotator.shards.builder import build_shards
from annotator.validate import validate_shards

FILE = "data/shard-00000.parquet"


@pytest.fixture(scope="module")
def clean(tmp_path_factory: pytest.TempPathFactory) -> Path:
    s = make_work(tmp_path_factory.mktemp("synth"), n_episodes=2, frames=40)
    out = tmp_path_factory.mktemp("shards") / "S"
    build_shards(s.work, s.cfg, s.episodes, out)
    return out


@pytest.fixture
def damaged(clean: Path, tmp_path: Path) -> Callable[[Callable[[pa.Table], pa.Table]], Path]:
    """Copy the clean shards and rewrite the data file through ``change`` (keeping row groups)."""

    def make(change: Callable[[pa.Table], pa.Table]) -> Path:
        out = tmp_path / "S"
        shutil.copytree(clean, out)
        t = pq.read_table(out / FILE)
        t2 = change(t)
        pq.write_table(t2, out / FILE, row_group_size=16)
        return out

    return make


def _set(t: pa.Table, name: str, values: list[object]) -> pa.Table:
    i = t.schema.get_field_index(name)
    return t.set_column(i, t.schema.field(name), pa.array(values, type=t.schema.field(name).type))


def _only_failure(report_text: str, kind: str) -> str:
    fails = [line for line in report_text.splitlines() if line.startswith("  FAIL")]
    assert len(fails) == 1 and fails[0].strip().startswith(f"FAIL {kind}:"), report_text
    return fails[0]


def test_clean_shards_pass(clean: Path) -> None:
    report = validate_shards(clean, sample=None)
    assert report.ok, report.render()
    assert report.rows == 80 and report.images_decoded == 240 - 6
    assert f"written by annotator 0.1.0, schema shard v{schemas.version('shard')}" in report.render()
    res = CliRunner().invoke(app, ["validate", str(clean)])
    assert res.exit_code == 0 and "ok   images" in res.output


def test_missing_column(damaged: Callable[..., Path]) -> None:
    out = damaged(lambda t: t.drop_columns(["observation.state"]))
    report = validate_shards(out)
    assert not report.ok
    line = _only_failure(report.render(), "columns")
    assert "column 'observation.state' is missing" in line
    res = CliRunner().invoke(app, ["validate", str(out)])
    assert res.exit_code == 2


def test_wrong_schema_version(damaged: Callable[..., Path]) -> None:
    def bump(t: pa.Table) -> pa.Table:
        meta = dict(t.schema.metadata)
        meta[schemas.SCHEMA_VERSION_KEY] = b"99"
        return t.replace_schema_metadata(meta)

    report = validate_shards(damaged(bump))
    line = _only_failure(report.render(), "schema_version")
    assert "schema version '99'" in line and FILE in line


def test_nan_in_state(damaged: Callable[..., Path]) -> None:
    def nan(t: pa.Table) -> pa.Table:
        st = t.column("observation.state").to_pylist()
        st[53][2] = float("nan")
        return _set(t, "observation.state", st)

    report = validate_shards(damaged(nan))
    # the NaN also makes the stats disagree with the data; the finite check names the row
    assert "FAIL finite:" in report.render()
    assert "row 53 (episode 1, frame 13): column 'observation.state' has a NaN" in report.render()


def test_non_monotonic_stamp(damaged: Callable[..., Path]) -> None:
    def swap(t: pa.Table) -> pa.Table:
        st = t.column("stamp_ns").to_pylist()
        st[10], st[11] = st[11], st[10]
        return _set(t, "stamp_ns", st)

    line = _only_failure(validate_shards(damaged(swap)).render(), "stamps")
    assert "row 11 (episode 0, frame 11): stamp_ns" in line


@pytest.mark.parametrize("how", ["truncated", "garbage"])
def test_corrupt_jpeg(damaged: Callable[..., Path], how: str) -> None:
    def corrupt(t: pa.Table) -> pa.Table:
        imgs = t.column("observation.images.head").to_pylist()
        good = imgs[27]
        imgs[27] = good[: len(good) // 2] if how == "truncated" else b"\xff\xd8" + bytes(range(256)) * 4
        return _set(t, "observation.images.head", imgs)

    line = _only_failure(validate_shards(damaged(corrupt)).render(), "images")
    assert "row 27 (episode 0, frame 27): column 'observation.images.head'" in line


def test_stats_inconsistent_or_missing(clean: Path, tmp_path: Path) -> None:
    out = tmp_path / "S"
    shutil.copytree(clean, out)
    stats = json.loads((out / "meta" / "stats.json").read_text())
    stats["action"]["mean"][3] += 0.5
    (out / "meta" / "stats.json").write_text(json.dumps(stats))
    line = _only_failure(validate_shards(out).render(), "stats")
    assert "'action.mean'[3]" in line
    (out / "meta" / "stats.json").unlink()
    assert "stats.json: missing" in _only_failure(validate_shards(out).render(), "meta")


def test_episode_table_mismatch(clean: Path, tmp_path: Path) -> None:
    out = tmp_path / "S"
    shutil.copytree(clean, out)
    lines = (out / "meta" / "episodes.jsonl").read_text().splitlines()
    ep = json.loads(lines[1])
    ep["length"] += 1
    ep["row_end"] += 1
    lines[1] = json.dumps(ep)
    (out / "meta" / "episodes.jsonl").write_text("\n".join(lines) + "\n")
    line = _only_failure(validate_shards(out).render(), "indices")
    assert "episode 1 has length 41 but 40 rows" in line


def test_nan_in_node_positions_names_column(damaged: Callable[..., Path]) -> None:
    def nan(t: pa.Table) -> pa.Table:
        g = t.column("graph.node_positions").to_pylist()
        g[5][0] = [np.inf, 0.0, 0.0]
        return _set(t, "graph.node_positions", g)

    line = _only_failure(validate_shards(damaged(nan)).render(), "finite")
    assert "row 5 (episode 0, frame 5): column 'graph.node_positions'" in line
