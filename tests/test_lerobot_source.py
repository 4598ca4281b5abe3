"""LeRobot datasets as a log source, and the round trip sim -> run -> export -> ingest the export -> run ->
export, which must give the same graph and CoT as the first pass and keep the dataset's own features."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from conftest import ROOT, pipeline_text

from annotator.lerobot.video import psnr
from annotator.shards import columns as C

PIPELINE2 = ROOT / "pipelines" / "lerobot_sim_food_preparation.toml"
NUM = re.compile(r"-?\d+\.\d+")


def cli(*args: str | Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    res = subprocess.run(
        [sys.executable, "-m", "annotator.cli", *map(str, args)],
        capture_output=True,
        text=True,
        env=env,
        cwd=ROOT,
    )
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    return res


def shard_rows(shards: Path) -> list[dict]:
    info = json.loads((shards / "meta" / "info.json").read_text())
    return [r for f in info["files"] for r in pq.read_table(shards / f).to_pylist()]


def same_text(a: str, b: str) -> bool:
    """Equal, but for printed numbers one unit apart in their last digit (float32 vs float64 state)."""
    if NUM.sub("#", a) != NUM.sub("#", b):
        return False
    for x, y in zip(NUM.findall(a), NUM.findall(b), strict=True):
        ulp = 10.0 ** -len(x.split(".")[1])
        if abs(float(x) - float(y)) > ulp * 1.01:
            return False
    return True


def close(a: object, b: object, tol: float = 1e-5) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return abs(a - b) <= tol
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(close(a[k], b[k], tol) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(close(x, y, tol) for x, y in zip(a, b, strict=True))
    return a == b


def add_foreign_feature(dataset: Path) -> None:
    """A feature we do not make (like a dataset's reward), to see it survive annotation."""
    path = dataset / "data" / "chunk-000" / "file-000.parquet"
    t = pq.read_table(path)
    t = t.append_column("next.reward", pa.array(np.arange(t.num_rows, dtype=np.float32) * 0.5))
    pq.write_table(t, path)
    info = json.loads((dataset / "meta" / "info.json").read_text())
    info["features"]["next.reward"] = {"dtype": "float32", "shape": [1], "names": None}
    (dataset / "meta" / "info.json").write_text(json.dumps(info))


@pytest.fixture(scope="module")
def first_pass(sim_log: Callable[..., Path], tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(shards, LeRobot export with depth) of the sim pipeline with box-only detections."""
    root = tmp_path_factory.mktemp("roundtrip")
    p1 = root / "p1.toml"
    # temporal = "none" in both passes: the second pass's detections are the first pass's graph, and a
    # causal tracker run again over them would confirm each object one frame later than the first did.
    p1.write_text(pipeline_text().replace('depth = "centroid"', 'depth = "centroid"\ntemporal = "none"')
                  + "\n[graph.noise]\nmasks = false\n")
    cli("run", sim_log(), "--pipeline", p1, "--work", root / "w1", "--out", root / "s1")
    cli("export", "--shards", root / "s1", "--out", root / "e1", "--depth")
    return root / "s1", root / "e1"


def test_streams_of_an_export(first_pass: tuple[Path, Path], tmp_path: Path) -> None:
    from annotator.config import load_pipeline
    from annotator.sources import detect_format, open_log

    shards, e1 = first_pass
    rows = shard_rows(shards)
    assert detect_format(e1)[0] == "lerobot"
    cfg = load_pipeline(PIPELINE2)
    with open_log(e1) as src:
        topics = src.topics()
        assert topics["/observation.images.head"].msgtype == "sensor_msgs/msg/Image"
        assert topics["/depth.head"].count == len(rows)
        msgs = list(src.messages(["/observation.state", "/observation.images.head", "/depth.head"]))
    states = [m.msg for m in msgs if m.topic == "/observation.state"]
    assert list(states[0].name) == list(cfg.robot.joints)  # the feature's names are the joint names
    assert [int(m.header.stamp.sec) * 10**9 + int(m.header.stamp.nanosec) for m in states] == [
        r[C.STAMP_NS] for r in rows
    ]  # header stamps: the export's true time
    assert np.array_equal(
        np.array([m.position for m in states], dtype=np.float32),
        np.array([r[C.OBSERVATION_STATE] for r in rows], dtype=np.float32),
    )
    depth = [m.msg for m in msgs if m.topic == "/depth.head"]
    for m, r in zip(depth, rows, strict=True):
        if r[C.depth_column("head")] is not None:
            assert bytes(m.data) == r[C.depth_column("head")]  # lossless
    log_times = [m.log_time_ns for m in msgs]
    assert log_times == sorted(log_times)


def test_v21_reads_like_v30(first_pass: tuple[Path, Path], tmp_path: Path) -> None:
    from annotator.sources import open_log

    shards, e1 = first_pass
    cli("export", "--shards", shards, "--out", tmp_path / "e21", "--version", "v2.1", "--depth")
    topics = ["/action", "/observation.images.left_wrist", "/depth.left_wrist"]
    with open_log(e1) as a, open_log(tmp_path / "e21") as b:
        assert a.topics() == b.topics()
        for x, y in zip(a.messages(topics), b.messages(topics), strict=True):
            assert (x.topic, x.log_time_ns) == (y.topic, y.log_time_ns)
            if x.topic == "/action":
                assert np.array_equal(x.msg.position, y.msg.position)
            elif x.topic.startswith("/depth"):
                assert bytes(x.msg.data) == bytes(y.msg.data)
            else:  # one mp4 for all episodes vs one per episode: other GOPs, the same frames within the codec
                img = (np.asarray(m.msg.data).reshape(m.msg.height, m.msg.width, 3) for m in (x, y))
                assert psnr(*img) > 40


@pytest.mark.slow
def test_round_trip_gives_the_same_graph_and_cot(first_pass: tuple[Path, Path], tmp_path: Path) -> None:
    from annotator.sources.lerobot_source import write_detections

    s1, e1_orig = first_pass
    e1 = tmp_path / "e1"
    import shutil

    shutil.copytree(e1_orig, e1)
    add_foreign_feature(e1)
    assert write_detections(e1, "head", tmp_path / "detections.jsonl") == len(shard_rows(s1))
    p2 = tmp_path / "p2.toml"
    p2.write_text(
        PIPELINE2.read_text()
        .replace('urdf = "../', f'urdf = "{ROOT}/')
        .replace(
            'detections_file = "detections.jsonl"', f'detections_file = "{tmp_path / "detections.jsonl"}"'
        )
        .replace('detector = "precomputed"', 'detector = "precomputed"\ntemporal = "none"')
    )
    cli("run", e1, "--pipeline", p2, "--work", tmp_path / "w2", "--out", tmp_path / "s2")
    a, b = shard_rows(s1), shard_rows(tmp_path / "s2")
    assert len(a) == len(b)
    exact = (
        C.FRAME_INDEX,
        C.STAMP_NS,
        C.TASK,
        C.OBSERVATION_STATE,
        C.ACTION,
        C.ACTION_IS_PAD,
        C.GRAPH_NODE_TYPES,
        C.GRAPH_NODE_LABELS,
        C.GRAPH_NODE_VALID,
        C.GRAPH_EDGE_INDEX,
    )
    for r, q in zip(a, b, strict=True):
        for col in exact:
            assert r[col] == q[col], (col, r[C.INDEX])
        # FK of the float32 state the shards (and LeRobot) store, not the first pass's float64 one
        np.testing.assert_allclose(r[C.GRAPH_NODE_POSITIONS], q[C.GRAPH_NODE_POSITIONS], rtol=0, atol=1e-5)
        assert close(
            [(d["label"], d["bbox"], d["valid"]) for d in r[C.DETECTIONS]],
            [(d["label"], d["bbox"], d["valid"]) for d in q[C.DETECTIONS]],
        )
        assert close(json.loads(r[C.COT_JSON]), json.loads(q[C.COT_JSON]))
        assert same_text(r[C.COT_TEXT], q[C.COT_TEXT]), r[C.INDEX]
    same = sum(r[C.COT_TEXT] == q[C.COT_TEXT] for r, q in zip(a, b, strict=True))
    assert same >= 0.98 * len(a)

    cli("export", "--shards", tmp_path / "s2", "--out", tmp_path / "e2", "--depth")
    d1 = pq.read_table(e1 / "data" / "chunk-000" / "file-000.parquet")
    d2 = pq.read_table(tmp_path / "e2" / "data" / "chunk-000" / "file-000.parquet")
    info2 = json.loads((tmp_path / "e2" / "meta" / "info.json").read_text())
    assert set(json.loads((e1 / "meta" / "info.json").read_text())["features"]) == set(info2["features"])
    for col in (
        "next.reward",
        "observation.state",
        "action",
        "command_valid",
        "stamp_ns",
        "graph.node_mask",
        "graph.edge_index",
        "cot.feasibility",
        "depth.head",
    ):
        assert d1[col].to_pylist() == d2[col].to_pylist(), col
    np.testing.assert_allclose(
        np.array(d1["graph.node_positions"].to_pylist(), dtype=np.float64),
        np.array(d2["graph.node_positions"].to_pylist(), dtype=np.float64),
        rtol=0,
        atol=1e-5,
    )


def test_broken_datasets_are_one_line_errors(first_pass: tuple[Path, Path], tmp_path: Path) -> None:
    import shutil

    _, e1 = first_pass
    env = {**os.environ, "PYTHONPATH": str(ROOT)}

    def ingest(d: Path) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [
                sys.executable,
                "-m",
                "annotator.cli",
                "ingest",
                str(d),
                "--pipeline",
                str(PIPELINE2),
                "--work",
                str(tmp_path / f"w_{d.name}"),
            ],
            capture_output=True,
            text=True,
            env=env,
        )

    old = tmp_path / "old"
    shutil.copytree(e1, old)
    info = json.loads((old / "meta" / "info.json").read_text())
    (old / "meta" / "info.json").write_text(json.dumps({**info, "codebase_version": "v1.6"}))
    res = ingest(old)
    assert res.returncode == 2 and "version 'v1.6'" in res.stderr and len(res.stderr.splitlines()) == 1
    novideo = tmp_path / "novideo"
    shutil.copytree(e1, novideo)
    (novideo / "videos" / "observation.images.head" / "chunk-000" / "file-000.mp4").unlink()
    res = ingest(novideo)
    assert res.returncode == 2 and "file-000.mp4" in res.stderr and len(res.stderr.splitlines()) == 1, (
        res.stderr
    )
