"""annotate export --format lerobot: layout and meta of v3.0 / v2.1, videos (PSNR of every frame), the
clock, actions that reproduce our chunks, the graph / CoT features, byte-identical reruns, bad input.

The real lerobot loader check is `make check-lerobot` (tools/check_lerobot.py, its own venv)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from _run_helpers import tree_bytes
from conftest import ROOT, pipeline_for

from annotator.lerobot import features as F
from annotator.lerobot.video import decode_image, decode_video, psnr
from annotator.shards import columns as C


def cli(*args: str | Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run(
        [sys.executable, "-m", "annotator.cli", *map(str, args)],
        capture_output=True,
        text=True,
        env=env,
        cwd=ROOT,
    )


@pytest.fixture(scope="module")
def shards(staged_work: Callable[..., Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    from annotator.config import load_pipeline
    from annotator.shards.builder import build_shards
    from annotator.workdir import Workdir

    work = Workdir(staged_work("cot"))
    out = tmp_path_factory.mktemp("lerobot") / "shards"
    build_shards(work, load_pipeline(pipeline_for("food_preparation")), work.episodes(), out)
    return out


@pytest.fixture(scope="module")
def v3(shards: Path) -> Path:
    out = shards.parent / "v3"
    res = cli("export", "--shards", shards, "--format", "lerobot", "--version", "v3.0", "--out", out)
    assert res.returncode == 0, res.stderr
    assert "gaps closed" in res.stdout
    return out


def rows(shards: Path) -> list[dict]:
    info = json.loads((shards / "meta" / "info.json").read_text())
    return [r for f in info["files"] for r in pq.read_table(shards / f).to_pylist()]


def test_v30_layout_meta_and_clock(shards: Path, v3: Path) -> None:
    info = json.loads((v3 / "meta" / "info.json").read_text())
    src = rows(shards)
    assert info["codebase_version"] == "v3.0" and info["fps"] == 30 and info["total_frames"] == len(src)
    assert (v3 / "meta" / "tasks.parquet").is_file() and (v3 / "meta" / "stats.json").is_file()
    feats = info["features"]
    for key in (
        "observation.state",
        "action",
        "observation.images.head",
        "timestamp",
        "frame_index",
        "index",
        "episode_index",
        "task_index",
        F.STAMP,
        F.NODE_POS,
        F.NODE_MASK,
        F.COT_TEXT,
        F.FEASIBILITY,
    ):
        assert key in feats, key
    assert feats["observation.images.head"]["info"]["video.codec"] == "av1"
    # nothing of ours looks like a policy input to lerobot (every observation* key is a STATE there)
    ours = [k for k in feats if F.is_ours(k)]
    assert not [k for k in ours if k.startswith(("observation", "action"))]
    ep = pq.read_table(v3 / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    assert [e["dataset_to_index"] - e["dataset_from_index"] for e in ep] == [e["length"] for e in ep]
    data = pq.read_table(v3 / "data" / "chunk-000" / "file-000.parquet")
    assert data.num_rows == len(src)
    assert data["index"].to_pylist() == list(range(len(src)))
    ts, fi = data["timestamp"].to_numpy(), data["frame_index"].to_numpy()
    assert np.allclose(ts, fi / 30, atol=1e-6)  # LeRobot's clock on contiguous frame indices
    assert data[F.STAMP].to_pylist() == [r[C.STAMP_NS] for r in src]  # the true time kept
    assert data["observation.state"].to_pylist() == [r[C.OBSERVATION_STATE] for r in src]
    gaps = info["graphcot"]["clock"]["gaps_closed"]
    stamps = np.array([r[C.STAMP_NS] for r in src])
    assert gaps == int((np.diff(stamps) > 1.5e9 / 30).sum()) and gaps > 0  # the sim drops head frames


def test_actions_reproduce_our_chunks(shards: Path, v3: Path) -> None:
    src = rows(shards)
    data = pq.read_table(v3 / "data" / "chunk-000" / "file-000.parquet")
    act = np.asarray(data["action"].to_pylist(), dtype=np.float32)
    ep = data["episode_index"].to_numpy()
    valid = data[F.COMMAND_VALID].to_numpy()
    compared = 0
    for t, r in enumerate(src):
        chunk = np.asarray(r[C.ACTION], dtype=np.float32)
        last = int(np.flatnonzero(ep == ep[t])[-1])
        idx = [min(t + k, last) for k in range(1, len(chunk) + 1)]  # LeRobot clamps at the episode end
        assert np.array_equal(act[idx], chunk), t
        compared += 1
    first = [int(np.flatnonzero(ep == e)[0]) for e in np.unique(ep)]
    assert not valid[first].any() and valid.sum() == len(src) - len(first)
    assert compared == len(src)


def test_graph_and_cot_features(shards: Path, v3: Path) -> None:
    src = rows(shards)
    info = json.loads((v3 / "meta" / "info.json").read_text())
    slots = [(s["type"], s["label"], s["repeat"]) for s in info["graphcot"]["graph"]["slots"]]
    data = pq.read_table(v3 / "data" / "chunk-000" / "file-000.parquet").to_pylist()
    for r, d in zip(src, data, strict=True):
        where = [slots.index(k) for k in F.frame_keys(r[C.GRAPH_NODE_TYPES], r[C.GRAPH_NODE_LABELS])]
        pos = np.asarray(d[F.NODE_POS], dtype=np.float32)
        assert np.array_equal(pos[where], np.asarray(r[C.GRAPH_NODE_POSITIONS], dtype=np.float32))
        assert sum(d[F.NODE_MASK]) == len(where) and all(d[F.NODE_MASK][s] for s in where)
        assert [d[F.NODE_VALID][s] for s in where] == r[C.GRAPH_NODE_VALID]
        edges = [e for e, m in zip(d[F.EDGES], d[F.EDGE_MASK], strict=True) if m]
        assert edges == [[where[a], where[b]] for a, b in r[C.GRAPH_EDGE_INDEX]]
        assert d[F.COT_TEXT] == r[C.COT_TEXT] and d[F.COT_JSON] == r[C.COT_JSON]
        assert d[F.FEASIBILITY] == json.loads(r[C.COT_JSON])["feasibility"]
        assert [x["label"] for x in json.loads(d[F.DETECTIONS])] == [x["label"] for x in r[C.DETECTIONS]]


def test_every_video_frame_is_35_db_or_better(shards: Path, v3: Path) -> None:
    src = rows(shards)
    for cam in ("head", "left_wrist"):
        mp4 = v3 / "videos" / f"observation.images.{cam}" / "chunk-000" / "file-000.mp4"
        frames = list(decode_video(mp4))
        assert len(frames) == len(src)
        assert all(abs(t - k / 30) < 1e-4 for k, (t, _) in enumerate(frames))  # pts = row / fps
        worst = min(
            psnr(img, decode_image(r[C.image_column(cam)], "test"))
            for (_, img), r in zip(frames, src, strict=True)
            if r[C.image_column(cam)] is not None
        )
        assert worst >= 35.0, worst


def test_rerun_is_byte_identical(shards: Path, v3: Path, tmp_path: Path) -> None:
    res = cli("export", "--shards", shards, "--out", tmp_path / "again")
    assert res.returncode == 0, res.stderr
    assert tree_bytes(tmp_path / "again") == tree_bytes(v3)


def test_v21_layout_h264_and_rename(shards: Path, tmp_path: Path) -> None:
    out = tmp_path / "v21"
    res = cli(
        "export",
        "--shards",
        shards,
        "--version",
        "v2.1",
        "--video-codec",
        "h264",
        "--rename",
        "head=cam_high",
        "--out",
        out,
    )
    assert res.returncode == 0, res.stderr
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v2.1" and info["total_videos"] == 3 and info["total_chunks"] == 1
    assert (
        "observation.images.cam_high" in info["features"]
        and "observation.images.head" not in info["features"]
    )
    eps = [json.loads(x) for x in (out / "meta" / "episodes.jsonl").read_text().splitlines()]
    assert (out / "meta" / "tasks.jsonl").is_file() and (out / "meta" / "episodes_stats.jsonl").is_file()
    import av

    for e in eps:
        i = e["episode_index"]
        assert pq.read_table(out / f"data/chunk-000/episode_{i:06d}.parquet").num_rows == e["length"]
        with av.open(str(out / f"videos/chunk-000/observation.images.cam_high/episode_{i:06d}.mp4")) as c:
            s = c.streams.video[0]
            assert s.codec_context.name == "h264"
            # lerobot's v2.1 -> v3.0 converter offsets episodes by each file's duration
            assert abs(float(s.duration * s.time_base) - e["length"] / 30) < 1e-6
    first = [r for r in rows(shards) if r[C.EPISODE_INDEX] == 0]
    frames = list(decode_video(out / "videos/chunk-000/observation.images.cam_high/episode_000000.mp4"))
    assert len(frames) == len(first)
    assert (
        min(
            psnr(img, decode_image(r[C.image_column("head")], "test"))
            for (_, img), r in zip(frames, first, strict=True)
            if r[C.image_column("head")]
        )
        >= 35.0
    )


@pytest.mark.parametrize(
    "args,needle",
    [
        (["--rename", "nope=x"], "no camera 'nope'"),
        (["--rename", "head"], "expected CAMERA=NEW_NAME"),
        (["--version", "v9"], "expected v3.0 or v2.1"),
        (["--video-codec", "vp9"], "--video-codec vp9"),
        (["--format", "rlds"], "unknown export format"),
    ],
)
def test_bad_options_are_one_line_exit_2(shards: Path, tmp_path: Path, args: list[str], needle: str) -> None:
    res = cli("export", "--shards", shards, "--out", tmp_path / "x", *args)
    assert res.returncode == 2 and needle in res.stderr and len(res.stderr.strip().splitlines()) == 1, (
        res.stderr
    )
    assert not (tmp_path / "x").exists() and not list(tmp_path.glob(".x.tmp-*"))


def test_refuses_other_folders(shards: Path, tmp_path: Path) -> None:
    res = cli("export", "--shards", tmp_path, "--out", tmp_path / "x")
    assert res.returncode == 2 and "meta/info.json: missing" in res.stderr
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "notes.txt").write_text("mine")
    res = cli("export", "--shards", shards, "--out", busy)
    assert res.returncode == 2 and "is not a LeRobot dataset" in res.stderr
    assert (busy / "notes.txt").read_text() == "mine"
