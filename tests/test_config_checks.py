"""Config checked up front: every float finite, every numeric range, named topics, the URDF's names.

Each case is a hostile edit of the shipped sim pipeline; the loader must refuse it with one line
naming the file and the key, before anything runs (the CLI: exit 2, no work folder written).
"""

from __future__ import annotations

import copy
import dataclasses
import math
import subprocess
import sys
import tomllib
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from conftest import ROOT, pipeline_for, pipeline_text

from annotator import config as c
from annotator import config_checks as checks
from annotator.config import pipeline_from_dict
from annotator.errors import ConfigError, RobotModelError

FOOD = pipeline_for("food_preparation")
BASE: dict[str, Any] = tomllib.loads(pipeline_text())

# section path in the TOML -> its dataclass
SECTIONS: dict[str, type] = {
    "cameras.head": c.CameraConfig, "streams": c.StreamsConfig, "align": c.AlignConfig,
    "graph": c.GraphConfig, "graph.noise": c.DetectorNoiseConfig, "cot": c.CotConfig,
    "cot.openai": c.OpenAIConfig, "episodes": c.EpisodesConfig, "shard": c.ShardConfig,
}


def edited(section: str, key: str, value: Any) -> dict[str, Any]:
    data = copy.deepcopy(BASE)
    table = data
    for part in section.split("."):
        table = table.setdefault(part, {})
    table[key] = value
    return data


def load(data: dict[str, Any], tmp_path: Path) -> c.PipelineConfig:
    return pipeline_from_dict(data, tmp_path / "p.toml")


def _fields(tp: type, want: type) -> list[str]:
    hints = typing.get_type_hints(tp)
    return [f.name for f in dataclasses.fields(tp) if hints[f.name] is want]


FLOAT_KEYS = [(s, k) for s, cls in SECTIONS.items() for k in _fields(cls, float)]
INT_KEYS = [(s, k) for s, cls in SECTIONS.items() for k in _fields(cls, int)]


def test_the_catalogue_covers_every_numeric_key() -> None:
    assert len(FLOAT_KEYS) >= 15 and ("shard", "val_fraction") in FLOAT_KEYS and ("shard", "zstd_level") in INT_KEYS
    ranged = {(s, k) for s, k, *_ in checks.RANGES} | {("cameras.head", "depth_scale")}
    seeds = {("graph.noise", "seed"), ("cot", "seed")}  # any integer seeds the noise / phrasing
    missing = (set(FLOAT_KEYS) | set(INT_KEYS)) - seeds - ranged
    assert not missing, f"numeric keys without a range check: {missing}"


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf], ids=["nan", "inf", "-inf"])
@pytest.mark.parametrize(("section", "key"), FLOAT_KEYS, ids=[f"{s}.{k}" for s, k in FLOAT_KEYS])
def test_every_float_key_must_be_finite(section: str, key: str, value: float, tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as err:
        load(edited(section, key, value), tmp_path)
    msg = str(err.value)
    assert f"[{section}] {key}" in msg and "finite" in msg and str(tmp_path / "p.toml") in msg


def test_a_nan_inside_a_float_list_is_named(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"\[cameras.head\] intrinsics\[2\]: expected a finite number"):
        load(edited("cameras.head", "intrinsics", [100.0, 100.0, math.nan, 60.0]), tmp_path)


OUT_OF_RANGE = [
    ("shard", "row_group_rows", 0), ("shard", "row_group_rows", -5), ("shard", "val_fraction", 2.0),
    ("shard", "val_fraction", 1.0), ("shard", "val_fraction", -0.1), ("shard", "zstd_level", 99),
    ("shard", "zstd_level", -200000), ("shard", "target_shard_mb", 0), ("shard", "action_horizon", -1),
    ("align", "state_max_gap_ms", -1.0), ("align", "camera_tolerance_ms", -1.0),
    ("graph", "min_score", 1.5), ("graph", "min_depth_m", 0.0), ("graph", "grasp_radius_m", -0.1),
    ("graph.noise", "miss_rate", 1.2), ("graph.noise", "box_jitter_px", -1.0),
    ("graph.noise", "false_positive_rate", -0.5), ("cot", "delta_t", 0), ("cot", "feasibility_frames", 0),
    ("cot", "grasp_max_distance_m", 0.0), ("cot", "gripper_closed_below_m", -0.01),
    ("cot.openai", "timeout_s", 0.0), ("cot.openai", "stride", 0), ("cot.openai", "concurrency", 0),
    ("cot.openai", "max_retries", 0), ("cot.openai", "backoff_s", -1.0), ("cot.openai", "max_tokens", 0),
    ("episodes", "gap_s", 0.0), ("episodes", "min_s", -1.0), ("cameras.head", "depth_scale", 0.0),
    ("cameras.head", "intrinsics", [0.0, 100.0, 80.0, 60.0]), ("cameras.head", "intrinsics", [1.0, 2.0]),
]


@pytest.mark.parametrize(("section", "key", "value"), OUT_OF_RANGE, ids=[f"{s}.{k}={v}" for s, k, v in OUT_OF_RANGE])
def test_every_range_is_checked_at_load_with_the_key_named(section: str, key: str, value: Any, tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as err:
        load(edited(section, key, value), tmp_path)
    assert f"[{section}] {key}" in str(err.value)


@pytest.mark.parametrize(("section", "key", "value"), [
    ("shard", "val_fraction", 0.0), ("shard", "zstd_level", 22), ("shard", "zstd_level", -5),
    ("shard", "row_group_rows", 1), ("align", "camera_tolerance_ms", 0.0), ("graph.noise", "miss_rate", 1.0),
])
def test_the_edges_of_the_ranges_are_accepted(section: str, key: str, value: Any, tmp_path: Path) -> None:
    load(edited(section, key, value), tmp_path)


def test_zstd_range_is_pyarrows() -> None:
    import pyarrow as pa

    assert checks.ZSTD_LEVELS == (pa.Codec.minimum_compression_level("zstd"), pa.Codec.maximum_compression_level("zstd"))


@pytest.mark.parametrize(("section", "key", "value"), [
    ("cameras.head", "rgb", ""), ("cameras.head", "rgb", "  "), ("cameras.head", "frame", ""),
    ("streams", "joint_state", ""), ("streams", "joint_state", "/"), ("robot", "base_frame", ""),
    ("cameras.head", "depth", " "), ("streams", "joint_command", "/"),
])
def test_required_topics_and_frames_must_be_named(section: str, key: str, value: str, tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as err:
        load(edited(section, key, value), tmp_path)
    assert f"[{section}] {key}" in str(err.value)


def test_an_empty_optional_topic_means_none(tmp_path: Path) -> None:
    cfg = load(edited("streams", "joint_command", ""), tmp_path)
    assert cfg.streams.joint_command == ""


@pytest.mark.parametrize(("key", "value", "named"), [
    ("joints", [*BASE["robot"]["joints"][:-1], "right_elbow"], "'right_elbow'"),
    ("joints", [*BASE["robot"]["joints"][:-1], "left_finger_joint2x"], "'left_finger_joint2x'"),
    ("end_effectors", ["left_tcp", "right_tool"], "'right_tool'"),
    ("base_frame", "world", "'world'"),
    ("graph_joints", ["left_joint1", "nope"], "'nope'"),
])
def test_urdf_names_are_checked_at_load(key: str, value: Any, named: str, tmp_path: Path) -> None:
    with pytest.raises(RobotModelError) as err:
        load(edited("robot", key, value), tmp_path)
    msg = str(err.value)
    assert f"[robot] {key}" in msg and named in msg and "bimanual_panda.urdf" in msg


def test_a_fixed_joint_and_a_broken_urdf_are_refused_at_load(tmp_path: Path) -> None:
    data = edited("robot", "joints", [*BASE["robot"]["joints"], "left_finger_joint2"])
    cfg = load(data, tmp_path)  # a mimic joint is movable: fine
    assert "left_finger_joint2" in cfg.robot.joints
    urdf = Path(BASE["robot"]["urdf"])
    fixed = next(line for line in urdf.read_text().splitlines() if 'type="fixed"' in line)
    name = fixed.split('name="')[1].split('"')[0]
    with pytest.raises(RobotModelError, match=rf"'{name}' is a fixed joint"):
        load(edited("robot", "joints", [*BASE["robot"]["joints"], name]), tmp_path)
    broken = tmp_path / "broken.urdf"
    broken.write_text(urdf.read_text()[:500])
    with pytest.raises(RobotModelError, match=r"\[robot\] urdf: .*broken.urdf: not well-formed XML at line"):
        load(edited("robot", "urdf", str(broken)), tmp_path)


def test_cli_nan_key_exits_2_and_writes_no_work_folder(tmp_path: Path) -> None:
    p = tmp_path / "p.toml"
    p.write_text(pipeline_text().replace("state_max_gap_ms = 20.0", "state_max_gap_ms = nan"))
    log = tmp_path / "x.mcap"
    log.write_bytes(b"\x89MCAP0\r\n")
    res = subprocess.run(
        [sys.executable, "-m", "annotator.cli", "ingest", str(log), "--pipeline", str(p), "--work", str(tmp_path / "w")],
        capture_output=True, text=True, check=False, cwd=ROOT,
    )
    assert res.returncode == 2, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "[align] state_max_gap_ms: expected a finite number" in lines[0], lines
    assert not (tmp_path / "w").exists()


def test_graph_camera_frame_unknown_to_urdf_and_tf_static_fails_at_ingest(
    sim_log: Callable[..., Path], tmp_path: Path
) -> None:
    """Found when ingest opens the log (from its /tf_static, before the payloads are read), not at the
    graph stage; nothing is written for the episode."""
    from annotator.config import load_pipeline
    from annotator.errors import GeometryError
    from annotator.stages.ingest import ingest_logs
    from annotator.workdir import Workdir

    toml = tmp_path / "p.toml"
    toml.write_text(pipeline_text().replace('frame = "head_camera_optical_frame"', 'frame = "head_camera_optical_frmae"'))
    cfg = load_pipeline(toml)
    work = tmp_path / "W"
    with pytest.raises(GeometryError) as err:
        list(ingest_logs([sim_log(seconds=1.0)], cfg, Workdir(work)))
    msg = str(err.value)
    assert "[cameras.head] frame 'head_camera_optical_frmae' is neither in /tf_static nor a link" in msg, msg
    assert not list(work.rglob("*.parquet")) and not list(work.rglob(".*tmp-*"))
