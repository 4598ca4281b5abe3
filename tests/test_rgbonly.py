"""RGB-only object nodes (#14): [graph] depth = "plane" places each detection on the known support surface
[graph] support_z_m; a [graph] camera without depth in a depth mode is a one-line config error (it used
to give detections=0 and a CoT that saw no objects, with shard and validate passing)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

from annotator.config import load_pipeline
from annotator.errors import ConfigError
from tests.conftest import ROOT, pipeline_text

HEAD_DEPTH = 'depth = "/head/depth/image_raw"\ninfo = "/head/color/camera_info"'


def _rgb_only(tmp_path: Path, graph: str = 'depth = "plane"\nsupport_z_m = 0.75', name: str = "rgb.toml") -> Path:
    """The sim pipeline with the head camera's depth left out, and ``graph`` as the [graph] depth keys."""
    text = pipeline_text()
    assert HEAD_DEPTH in text and 'depth = "centroid"' in text
    text = text.replace(HEAD_DEPTH, 'info = "/head/color/camera_info"').replace('depth = "centroid"', graph)
    path = tmp_path / name
    path.write_text(text)
    return path


def _annotate(*args: str | Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "annotator.cli", *map(str, args)], cwd=ROOT,
                          env={**os.environ, "MUJOCO_GL": "egl"}, capture_output=True, text=True, timeout=600)


@pytest.mark.parametrize(
    ("graph", "message"),
    [
        ('depth = "centroid"', r"\[graph\] depth: mode 'centroid' needs a depth image but camera 'head' has none"),
        ('depth = "plane"', r"\[graph\] support_z_m: depth = \"plane\" needs the height"),
        ('depth = "plane"\nsupport_z_m = nan', r"\[graph\] support_z_m: expected a finite number, got nan"),
        ('depth = "plane"\nsupport_z_m = 0.75\nplane_shape = "cube"', r"\[graph\] plane_shape: expected one of"),
    ],
)
def test_rgb_only_config_errors_name_the_key(tmp_path: Path, graph: str, message: str) -> None:
    path = _rgb_only(tmp_path, graph)
    with pytest.raises(ConfigError, match=message) as err:
        load_pipeline(path)
    assert str(path) in str(err.value) and "\n" not in str(err.value)


def test_graph_camera_without_depth_exits_2_at_config_load(tmp_path: Path, sim_log: Callable[..., Path]) -> None:
    path = _rgb_only(tmp_path, 'depth = "median"')
    res = _annotate("ingest", sim_log(), "--pipeline", path, "--work", tmp_path / "W")
    assert res.returncode == 2, res.stdout + res.stderr
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "[graph] depth" in lines[0] and 'depth = \\"plane\\"' not in lines[0], lines
    assert not (tmp_path / "W" / "episodes").exists()


def test_plane_mode_runs_to_valid_shards_close_to_the_truth(tmp_path: Path, sim_log: Callable[..., Path]) -> None:
    from annotator import artifacts
    from annotator.perception.evaluation import evaluate_objects
    from annotator.workdir import Workdir

    path = _rgb_only(tmp_path)
    cfg = load_pipeline(path)
    assert cfg.cameras["head"].depth == "" and cfg.graph.depth == "plane"
    log = sim_log()
    work, out = tmp_path / "W", tmp_path / "S"
    res = _annotate("run", log, "--pipeline", path, "--work", work, "--out", out)
    assert res.returncode == 0, res.stdout + res.stderr
    assert _annotate("validate", out).returncode == 0
    w = Workdir(work)
    (episode,) = w.episodes()
    # The head depth never entered the pipeline: not ingested, not aligned.
    assert not artifacts.stream_path(w, episode, "head.depth").exists()
    ev = evaluate_objects(w, episode)
    rest, moving = ev.summary(False), ev.summary(True)
    assert rest["n"] > 500 and moving["n"] > 50
    # On the table, from the box alone (benchmarks/bench_rgbonly.py at 320x240: 26 mm median); carried
    # objects go to the end effector as in the depth modes.
    assert rest["median_mm"] < 45.0, rest
    assert moving["median_mm"] < 15.0 and moving["p95_mm"] < 40.0, moving
    g = artifacts.read_graph(w.require(episode, "graph") / artifacts.GRAPH_FILE)
    methods = {d["method"] for f in g.column("detections").to_pylist() for d in f}
    # [graph] temporal = "causal" (default): resting objects fused over frames, missed ones carried forward.
    assert {"plane", "grasp"} <= methods <= {"plane", "grasp", "fused", "predicted"}, methods
    # The CoT sees the objects (it said "I see no objects" before) and finds the spicy river food.
    import pyarrow.parquet as pq

    cot = pq.read_table(w.require(episode, "cot") / artifacts.COT_FILE)
    first = json.loads(cot.column("json").to_pylist()[0])
    assert "no objects" not in cot.column("text").to_pylist()[0].lower()
    assert "feasib" in json.dumps(first) and '"none"' not in json.dumps(first), first
    shard = pq.read_table(sorted(out.rglob("*.parquet"))[0])
    names = shard.schema.names
    assert "observation.depth.left_wrist" in names and "observation.depth.head" not in names
