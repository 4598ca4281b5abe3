"""The shard stage on a synthetic work folder (tests/_synthetic.py) and on a simulated one."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from _synthetic import CAMERAS, Synthetic, make_work

from annotator import schemas
from annotator.errors import WorkdirError
from annotator.shards.builder import build_shards
from annotator.shards.meta import split_episodes
from annotator.shards.payloads import depth_to_mm
from annotator.shards.rows import action_chunks

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def synth(tmp_path_factory: pytest.TempPathFactory) -> Synthetic:
    return make_work(tmp_path_factory.mktemp("synth"), n_episodes=3, frames=40)


@pytest.fixture(scope="module")
def shards(synth: Synthetic, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("shards") / "S"
    build_shards(synth.work, synth.cfg, synth.episodes, out)
    return out


def _table(shards: Path):  # type: ignore[no-untyped-def]
    info = json.loads((shards / "meta" / "info.json").read_text())
    return pq.read_table([shards / f for f in info["files"]]) if len(info["files"]) > 1 else pq.read_table(
        shards / info["files"][0]
    ), info


def test_rows_match_the_work_folder(synth: Synthetic, shards: Path) -> None:
    t, info = _table(shards)
    H, F = synth.cfg.action_horizon, 40
    assert t.num_rows == 3 * F
    assert t.column("index").to_pylist() == list(range(3 * F))
    rows = t.to_pylist()
    for r in rows:
        ep = synth.episodes[r["episode_index"]]
        f = r["frame_index"]
        np.testing.assert_array_equal(np.float32(r["observation.state"]), np.float32(synth.state[ep][f]))
        # the chunk a_{t+1..t+H}: the commands in effect at the next H frames, the last one repeated past the end
        want = [synth.command[ep][min(k, F - 1)] for k in range(f + 1, f + H + 1)]
        np.testing.assert_array_equal(np.float32(r["action"]), np.float32(want))
        assert r["action_is_pad"] == [k >= F for k in range(f + 1, f + H + 1)]
        assert r["stamp_ns"] == synth.stamps[ep][f]
        assert r["timestamp"] == pytest.approx((synth.stamps[ep][f] - synth.stamps[ep][0]) / 1e9)
        assert r["task"] == synth.cfg.cot.instruction and r["task_index"] == 0
        assert len(r["graph.node_positions"]) == len(r["graph.node_types"]) == len(r["graph.node_valid"])
        assert r["cot.text"].startswith("I see ")
        for c in CAMERAS:
            dropped = f in synth.dropped[ep].get(c, [])
            assert (r[f"observation.images.{c}"] is None) == dropped
            assert (r[f"observation.depth.{c}"] is None) == dropped
    # images are the ingest bytes, not re-encoded; depth decodes to the exact uint16 millimetres
    ep0 = synth.episodes[0]
    ingest = pq.read_table(synth.work.stage_dir(ep0, "ingest") / "streams" / "left_wrist.rgb.parquet")
    kept = [f for f in range(F) if f not in synth.dropped[ep0]["left_wrist"]]
    got = {r["frame_index"]: r["observation.images.left_wrist"] for r in rows if r["episode_index"] == 0}
    for i, f in enumerate(kept):
        assert got[f] == ingest.column("data")[i].as_py()
    dep = pq.read_table(synth.work.stage_dir(ep0, "ingest") / "streams" / "head.depth.parquet")
    h, w = info["cameras"]["head"]["depth"]["shape"]
    first = np.frombuffer(rows[0]["observation.depth.head"], "<u2").reshape(h, w)
    np.testing.assert_array_equal(first, np.frombuffer(dep.column("data")[0].as_py(), "<u2").reshape(h, w))


def test_meta_info_stats_split(synth: Synthetic, shards: Path) -> None:
    t, info = _table(shards)
    meta = pq.read_schema(shards / info["files"][0]).metadata
    assert meta[schemas.SCHEMA_VERSION_KEY] == str(schemas.version("shard")).encode()
    assert info["schema"]["version"] == schemas.version("shard")
    assert info["fps"] == pytest.approx(30.0, abs=0.01)
    J, H = len(synth.cfg.robot.joints), synth.cfg.action_horizon
    assert info["features"]["action"]["shape"] == [H, J]
    assert info["features"]["observation.state"]["names"] == list(synth.cfg.robot.joints)
    assert info["cameras"]["head"]["K"][0] == 50.0
    assert info["cameras"]["head"]["extrinsics"]["static"] is True
    assert info["cameras"]["left_wrist"]["extrinsics"]["parent"] == "left_hand"
    assert info["robot"]["name"] == "synthetic_bimanual" and info["pipeline"]["hash"] == synth.cfg.hash()
    assert info["totals"]["frames"] == t.num_rows
    episodes = [json.loads(x) for x in (shards / "meta" / "episodes.jsonl").read_text().splitlines()]
    assert [e["episode"] for e in episodes] == synth.episodes
    assert [(e["row_start"], e["row_end"]) for e in episodes] == [(0, 40), (40, 80), (80, 120)]
    assert [e["variant"] for e in episodes] == [1, 2, 3]
    stats = json.loads((shards / "meta" / "stats.json").read_text())
    state = np.asarray(t.column("observation.state").to_pylist(), np.float64)
    np.testing.assert_allclose(stats["observation.state"]["mean"], state.mean(0), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(stats["observation.state"]["std"], state.std(0), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(
        stats["observation.state"]["q99"], np.quantile(state, 0.99, axis=0, method="inverted_cdf")
    )
    act = np.asarray(t.column("action").to_pylist(), np.float64)
    pad = np.asarray(t.column("action_is_pad").to_pylist(), bool)
    valid = act[~pad]
    np.testing.assert_allclose(stats["action"]["mean"], valid.mean(0), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(
        stats["action"]["q01"], np.quantile(valid, 0.01, axis=0, method="inverted_cdf")
    )
    assert stats["action"]["count"] == len(valid)
    split = json.loads((shards / "meta" / "split.json").read_text())
    assert sorted(split["train"] + split["validation"]) == [0, 1, 2] and len(split["validation"]) == 1
    assert split == json.loads((shards / "meta" / "split.json").read_text())
    assert split_episodes(synth.episodes, 0.25) == {k: split[k] for k in ("train", "validation")}


def test_rerun_is_byte_identical_and_replaces(synth: Synthetic, shards: Path, tmp_path: Path) -> None:
    again = tmp_path / "S2"
    build_shards(synth.work, synth.cfg, list(reversed(synth.episodes)), again)
    files = sorted(p.relative_to(shards) for p in shards.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(again) for p in again.rglob("*") if p.is_file())
    for f in files:
        assert (shards / f).read_bytes() == (again / f).read_bytes(), f
    # rebuilding into an existing shard folder replaces it; a foreign folder is refused
    build_shards(synth.work, synth.cfg, synth.episodes[:1], again)
    assert json.loads((again / "meta" / "info.json").read_text())["totals"]["episodes"] == 1
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir())
    foreign = tmp_path / "other"
    foreign.mkdir()
    (foreign / "x.txt").write_text("keep me")
    with pytest.raises(WorkdirError, match="not a shard folder"):
        build_shards(synth.work, synth.cfg, synth.episodes, foreign)


def test_small_target_makes_several_shards(synth: Synthetic, tmp_path: Path) -> None:
    import dataclasses

    cfg = dataclasses.replace(synth.cfg, shard=dataclasses.replace(synth.cfg.shard, target_shard_mb=0))
    summary = build_shards(synth.work, cfg, synth.episodes, tmp_path / "S")
    assert summary["shards"] == 3
    episodes = [json.loads(x) for x in (tmp_path / "S" / "meta" / "episodes.jsonl").read_text().splitlines()]
    assert [e["shard"] for e in episodes] == [f"data/shard-{i:05d}.parquet" for i in range(3)]
    md = pq.read_metadata(tmp_path / "S" / episodes[0]["shard"])
    assert [md.row_group(g).num_rows for g in range(md.num_row_groups)] == [16, 16, 8]


def test_loads_with_hf_datasets_and_pyarrow(shards: Path) -> None:
    import pyarrow.dataset as pads
    from datasets import load_dataset

    files = sorted(str(p) for p in (shards / "data").glob("*.parquet"))
    ds = load_dataset("parquet", data_files=files, split="train")
    assert len(ds) == 120
    row = ds[41]
    assert row["episode_index"] == 1 and row["frame_index"] == 1
    assert np.asarray(row["action"]).shape == (8, 6)
    assert row["observation.images.head"][:2] == b"\xff\xd8"
    table = pads.dataset(files, format="parquet").to_table(columns=["episode_index", "observation.state"])
    assert table.num_rows == 120


def test_sigkill_mid_write_leaves_nothing_complete(synth: Synthetic, tmp_path: Path) -> None:
    out = tmp_path / "S"
    code = f"""
import os, signal, sys
sys.path.insert(0, {str(ROOT / "tests")!r})
import pyarrow.parquet as pq
from annotator.workdir import Workdir
from annotator.shards.builder import build_shards
orig = pq.ParquetWriter.write_table
calls = []
def write(self, *a, **k):
    orig(self, *a, **k)
    calls.append(1)
    if len(calls) == 4:
        os.kill(os.getpid(), signal.SIGKILL)
pq.ParquetWriter.write_table = write
work = Workdir({str(synth.work.root)!r})
build_shards(work, work.load_pipeline(), work.episodes(), __import__('pathlib').Path({str(out)!r}))
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=120)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()
    assert not out.exists()
    leftovers = list(tmp_path.iterdir())
    assert all(p.name.startswith(".S.tmp-") for p in leftovers) and leftovers
    assert not any((p / "meta" / "info.json").exists() for p in leftovers)


def test_action_chunks_and_depth_units() -> None:
    cmd = np.arange(5, dtype=np.float64)[:, None] * np.ones((1, 2))
    valid = np.array([True, True, False, True, True])
    vals, pad = action_chunks(cmd, valid, np.array([0, 3]), 3, np.zeros(2))
    assert pad.tolist() == [[False, True, False], [False, True, True]]
    assert vals[:, :, 0].tolist() == [[1, 1, 3], [4, 4, 4]]
    m = np.array([[0.5, np.nan], [1.2345, 70.0]], dtype="<f4")
    assert depth_to_mm(m.tobytes(), "32FC1", 2, 2, 8, 1.0).tolist() == [[500, 0], [1234, 65535]]
    raw = np.array([[1000, 2], [3, 4]], dtype="<u2")
    assert depth_to_mm(raw.tobytes(), "16UC1", 2, 2, 4, 0.0001).tolist() == [[100, 0], [0, 0]]
    assert depth_to_mm(raw.tobytes(), "16UC1", 2, 2, 4, 0.001).tolist() == raw.tolist()


def test_shard_simulated_episode(staged_work, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    from annotator.validate import validate_shards
    from annotator.workdir import Workdir

    work = Workdir(staged_work("cot"))
    cfg = work.load_pipeline()
    summary = build_shards(work, cfg, work.episodes(), tmp_path / "S")
    assert summary["episodes"] == 1 and summary["frames"] > 0
    report = validate_shards(tmp_path / "S")
    assert report.ok, report.render()
    t = pq.read_table(tmp_path / "S" / "data" / "shard-00000.parquet")
    (ep,) = work.episodes()
    frames = pq.read_table(work.stage_dir(ep, "align") / "frames.parquet", columns=["frame_index", "state"])
    by_frame = dict(
        zip(frames.column("frame_index").to_pylist(), frames.column("state").to_pylist(), strict=True)
    )
    for f, s in zip(
        t.column("frame_index").to_pylist()[:20], t.column("observation.state").to_pylist()[:20], strict=True
    ):
        np.testing.assert_array_equal(np.float32(s), np.float32(by_frame[f]))
    assert os.path.getsize(tmp_path / "S" / "meta" / "stats.json") > 0


def test_simulated_images_null_exactly_where_align_paired_nothing(staged_work, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    from annotator.artifacts import open_log_payloads
    from annotator.workdir import Workdir

    work = Workdir(staged_work("cot"))
    cfg = work.load_pipeline()
    build_shards(work, cfg, work.episodes(), tmp_path / "S")
    (ep,) = work.episodes()
    t = pq.read_table(tmp_path / "S" / "data" / "shard-00000.parquet")
    frames = pq.read_table(work.stage_dir(ep, "align") / "frames.parquet")
    pos = {f: i for i, f in enumerate(frames.column("frame_index").to_pylist())}
    kept = [pos[f] for f in t.column("frame_index").to_pylist()]
    for cam in cfg.cameras:
        rows = frames.column(f"{cam}.rgb.row").to_pylist()
        unmatched = [rows[i] is None for i in kept]
        assert [v is None for v in t.column(f"observation.images.{cam}").to_pylist()] == unmatched
        i = next(j for j, u in enumerate(unmatched) if not u)
        with open_log_payloads(work.stage_dir(ep, "ingest"), cfg, {f"{cam}.rgb": np.array([rows[kept[i]]])}) as lp:
            logged = lp.get(f"{cam}.rgb", rows[kept[i]]).tobytes()  # the colour stays in the log until the shards
        assert t.column(f"observation.images.{cam}")[i].as_py() == logged
    assert not any(v is None for v in t.column(f"observation.images.{cfg.align.reference}").to_pylist())


def test_missing_upstream_stage_names_the_command(tmp_path: Path) -> None:
    s = make_work(tmp_path / "w", n_episodes=1, frames=12)
    (s.work.stage_dir(s.episodes[0], "cot") / "DONE.json").unlink()
    with pytest.raises(WorkdirError, match=r"no complete 'cot' output; run 'annotate cot"):
        build_shards(s.work, s.cfg, s.episodes, tmp_path / "S")
    assert not (tmp_path / "S").exists()
