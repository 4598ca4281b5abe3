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


# ------------------------------------------------------------- what trainers rely on: time and footers


def _shift(t: pa.Table, name: str, rows: range, by: float) -> pa.Table:
    v = t.column(name).to_pylist()
    for i in rows:
        v[i] = v[i] + (type(v[i]))(by)
    return _set(t, name, v)


def test_timestamp_going_backwards(damaged: Callable[..., Path]) -> None:
    def back(t: pa.Table) -> pa.Table:
        ts = t.column("timestamp").to_pylist()
        ts[12] = ts[10]
        return _set(t, "timestamp", ts)

    line = _only_failure(validate_shards(damaged(back)).render(), "stamps")
    assert "row 12 (episode 0, frame 12): timestamp" in line


def test_timestamp_shifted_from_the_stamps(damaged: Callable[..., Path]) -> None:
    line = _only_failure(validate_shards(damaged(lambda t: _shift(t, "timestamp", range(40, 80), 0.5))).render(),
                         "stamps")
    assert "row 40 (episode 1, frame 0): timestamp 0.500000000 s is not (stamp_ns" in line


def test_one_stamp_shifted_but_still_increasing(damaged: Callable[..., Path]) -> None:
    line = _only_failure(validate_shards(damaged(lambda t: _shift(t, "stamp_ns", range(20, 21), 5_000_000))).render(),
                         "stamps")
    assert "row 20 (episode 0, frame 20): timestamp" in line


def test_stamp_ns_zero(damaged: Callable[..., Path]) -> None:
    def zero(t: pa.Table) -> pa.Table:
        st = t.column("stamp_ns").to_pylist()
        st[0] = 0
        return _set(t, "stamp_ns", st)

    line = _only_failure(validate_shards(damaged(zero)).render(), "stamps")
    assert "row 0 (episode 0, frame 0): stamp_ns 0 is not a time" in line


def test_timestamp_within_a_microsecond_passes(damaged: Callable[..., Path]) -> None:
    report = validate_shards(damaged(lambda t: _shift(t, "timestamp", range(1, 80, 2), 0.9e-6)))
    assert report.ok, report.render()


def test_row_group_statistics_that_disagree_with_the_data(clean: Path, tmp_path: Path) -> None:
    """A footer whose max of ``stamp_ns`` (row group 0) is not the data's: the bytes of the value are
    patched in place (same length), the pages stay as written."""
    import struct

    out = tmp_path / "S"
    shutil.copytree(clean, out)
    f = out / FILE
    pf = pq.ParquetFile(f)
    j = pf.schema_arrow.names.index("stamp_ns")
    real = pf.metadata.row_group(0).column(j).statistics.max
    raw = bytearray(f.read_bytes())
    footer_len = struct.unpack("<i", raw[-8:-4])[0]
    start = len(raw) - 8 - footer_len
    old, new = struct.pack("<q", real), struct.pack("<q", real + 7)
    footer = bytes(raw[start:-8])
    assert footer.count(old) >= 1
    raw[start:-8] = footer.replace(old, new)
    f.write_bytes(bytes(raw))
    assert pq.ParquetFile(f).metadata.row_group(0).column(j).statistics.max == real + 7
    line = _only_failure(validate_shards(out).render(), "statistics")
    assert f"row group 0, column 'stamp_ns': the footer's max is {real + 7}, the data's is {real}" in line


def test_clean_shards_pass_every_time_check(clean: Path) -> None:
    text = validate_shards(clean).render()
    assert "  ok   stamps" in text and "  ok   statistics" in text
