"""Hardening against bad input: a catalogue of real damaged or wrong inputs, each made here.

Every case must give a one-line error naming the file and the culprit (topic, key, joint, link,
frame), exit code 2 from the CLI, and leave no partial output behind. Damaged logs are re-written
from a short simulated log (``sim_log(seconds=1.0)``) with ``open_log_writer``: a topic removed or
retyped, stamps moved, frames removed, depth zeroed.

Decisions documented here (and in pipelines/README.md):
- A camera gap longer than the tolerance is not an error. In a non-reference camera the frames of the
  gap are flagged (``<c>.rgb.valid`` / ``valid`` false), the others are untouched. In the reference
  camera the gap has no rows at all, and align's report (``warnings``) names the topic, the gap's
  length and where it is.
- An all-zero depth image flags the object nodes of its frames (NaN, ``node_valid`` false, a reason
  naming the depth); a graph camera whose depth is zero in *every* frame is a ``GeometryError``: the
  graph would have no object positions at all.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import shutil
import subprocess
import sys
from collections.abc import Callable, Iterable
from contextlib import redirect_stdout
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import ROOT, pipeline_for, pipeline_text

from annotator import rosmsg
from annotator.config import PipelineConfig, load_pipeline
from annotator.errors import (
    AlignmentError,
    AnnotatorError,
    ConfigError,
    GeometryError,
    RobotModelError,
    StampError,
    TopicError,
)
from annotator.sim.writers import open_log_writer
from annotator.sources import Message, open_log
from annotator.stages.ingest import ingest_logs
from annotator.stages.runner import run_stage
from annotator.workdir import Workdir

PIPELINE = pipeline_for("food_preparation")
Out = list[tuple[str, str, int, Any]]


# ------------------------------------------------------------------------------------------ helpers


def rewrite(src: Path, dst: Path, fn: Callable[[Message], Iterable[tuple[str, str, int, Any]]]) -> Path:
    """Write ``dst`` (same format) from ``src`` with every message passed through ``fn``."""
    with open_log(src) as log, open_log_writer(dst, "mcap") as out:
        for m in log.messages():
            for topic, msgtype, t, msg in fn(m):
                out.write(topic, msgtype, t, msg)
        for name, record in log.metadata().items():
            out.set_metadata(name, record)
    return dst


def keep(m: Message) -> Out:
    return [(m.topic, m.msgtype, m.log_time_ns, m.msg)]


def cli(*args: str | Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "MUJOCO_GL": "egl"}
    return subprocess.run(
        [sys.executable, "-m", "annotator.cli", *map(str, args)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )


def one_line(text: str, *names: str) -> str:
    """The error text is one line and names every one of ``names``."""
    text = text.strip()
    assert "\n" not in text, text
    assert "Traceback" not in text, text
    for name in names:
        assert name in text, (name, text)
    return text


def assert_cli_error(res: subprocess.CompletedProcess[str], *names: str) -> str:
    assert res.returncode == 2, (res.returncode, res.stdout, res.stderr)
    line = one_line(res.stderr, *names)
    assert line.startswith("error: "), line
    return line


def assert_no_partial_output(work: Path, episode: str, stage: str) -> None:
    """The failed stage left neither its folder nor a temporary one (earlier stages stay complete)."""
    ep = work / "episodes" / episode
    assert not (ep / stage).exists(), sorted(p.name for p in (ep / stage).rglob("*"))
    if ep.is_dir():
        assert not [p for p in ep.iterdir() if p.name.startswith(".")], list(ep.iterdir())


def ingest(log: Path, work: Path, cfg: PipelineConfig | None = None) -> str:
    ((episode, _stats),) = list(ingest_logs([log], cfg or load_pipeline(PIPELINE), Workdir(work)))
    return episode


def stage(name: str, episode: str, work: Path, cfg: PipelineConfig | None = None) -> dict[str, Any]:
    with redirect_stdout(io.StringIO()):
        return run_stage(name, episode, cfg or load_pipeline(PIPELINE), Workdir(work)).stats


@pytest.fixture(scope="module")
def short_log(sim_log: Callable[..., Path]) -> Path:
    return sim_log(seconds=1.0)


@pytest.fixture(scope="module")
def short_work(short_log: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """The undamaged short log, ingested and aligned (read-only: copy it)."""
    work = tmp_path_factory.mktemp("short") / "W"
    episode = ingest(short_log, work)
    stage("align", episode, work)
    return work, episode


def head_stamps(log: Path, topic: str = "/head/color/image_raw/compressed") -> np.ndarray:
    with open_log(log) as src:
        return np.array([rosmsg.stamp_ns(m.msg.header.stamp) for m in src.messages([topic])], dtype=np.int64)


# ------------------------------------------------------------------------------------------ the log file


def test_truncated_mcap(short_log: Path, tmp_path: Path) -> None:
    bad = tmp_path / "cut.mcap"
    data = short_log.read_bytes()
    bad.write_bytes(data[: len(data) // 2])
    res = cli("ingest", bad, "--pipeline", PIPELINE, "--work", tmp_path / "W")
    assert_cli_error(res, str(bad), "truncated")
    assert_no_partial_output(tmp_path / "W", "cut", "ingest")


@pytest.mark.parametrize(("content", "what"), [(b"", "empty"), (b"name,value\n1,2\n" * 40, "not a log")])
def test_empty_file_and_not_a_log(content: bytes, what: str, tmp_path: Path) -> None:
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(content)
    res = cli("ingest", bad, "--pipeline", PIPELINE, "--work", tmp_path / "W")
    assert_cli_error(res, str(bad), what)
    assert_no_partial_output(tmp_path / "W", "bad", "ingest")


def test_missing_required_topic(short_log: Path, tmp_path: Path) -> None:
    topic = "/left_wrist/depth/image_raw"
    bad = rewrite(short_log, tmp_path / "nodepth.mcap", lambda m: [] if m.topic == topic else keep(m))
    res = cli("ingest", bad, "--pipeline", PIPELINE, "--work", tmp_path / "W")
    line = assert_cli_error(res, str(bad), topic, "[cameras.left_wrist] depth")
    assert "not in the log" in line
    assert_no_partial_output(tmp_path / "W", "nodepth", "ingest")


def test_topic_of_the_wrong_type(short_log: Path, tmp_path: Path) -> None:
    def retype(m: Message) -> Out:
        if m.topic == "/joint_commands":
            return [(m.topic, "std_msgs/msg/String", m.log_time_ns, rosmsg.string("not a joint state"))]
        return keep(m)

    bad = rewrite(short_log, tmp_path / "retyped.mcap", retype)
    with pytest.raises(TopicError) as err:
        ingest(bad, tmp_path / "W")
    one_line(str(err.value), str(bad), "/joint_commands", "std_msgs/msg/String", "sensor_msgs/msg/JointState")
    assert_no_partial_output(tmp_path / "W", "retyped", "ingest")


def test_missing_camera_info_without_intrinsics(short_log: Path, tmp_path: Path) -> None:
    topic = "/head/color/camera_info"
    bad = rewrite(short_log, tmp_path / "noinfo.mcap", lambda m: [] if m.topic == topic else keep(m))
    with pytest.raises(GeometryError) as err:
        ingest(bad, tmp_path / "W")
    one_line(str(err.value), str(bad), "'head'", topic, "intrinsics")
    assert_no_partial_output(tmp_path / "W", "noinfo", "ingest")
    # ... and what the message says to do works: intrinsics in the config are used instead.
    cfg = load_pipeline(PIPELINE)
    fx = 0.5 * 120 / np.tan(np.radians(60) / 2)
    head = dataclasses.replace(cfg.cameras["head"], intrinsics=(fx, fx, 79.5, 59.5))
    cfg = dataclasses.replace(cfg, cameras={**cfg.cameras, "head": head})
    episode = ingest(bad, tmp_path / "W", cfg)
    info = Workdir(tmp_path / "W").done_record(episode, "ingest")
    assert info is not None
    cam = json.loads((tmp_path / "W/episodes/noinfo/ingest/camera_info.json").read_text())["head"]
    assert (
        cam["source"] == "config"
        and cam["K"][0] == pytest.approx(fx)
        and (cam["width"], cam["height"]) == (160, 120)
    )


# ------------------------------------------------------------------------------------------ stamps and gaps


def test_non_monotonic_reference_stamps(short_log: Path, tmp_path: Path) -> None:
    topic = "/head/color/image_raw/compressed"
    seen = {"n": 0}

    def step_back(m: Message) -> Out:
        if m.topic == topic:
            seen["n"] += 1
            if seen["n"] == 10:  # frame 9 stamped 100 ms too early: before frame 8
                m.msg.header.stamp = rosmsg.stamp(rosmsg.stamp_ns(m.msg.header.stamp) - 100_000_000)
        return keep(m)

    bad = rewrite(short_log, tmp_path / "backwards.mcap", step_back)
    work = tmp_path / "W"
    ingest(bad, work)
    res = cli("align", "--work", work)
    assert_cli_error(res, "head.rgb.parquet", topic, "row 9", "row 8")
    assert_no_partial_output(work, "backwards", "align")


def test_duplicate_stamps(short_log: Path, tmp_path: Path) -> None:
    prev: dict[str, Any] = {}

    def duplicate(m: Message) -> Out:
        if m.topic == "/joint_states":
            if prev.get("n") == 20:  # message 20 repeats the stamp of message 19
                m.msg.header.stamp = prev["stamp"]
            prev["stamp"], prev["n"] = m.msg.header.stamp, prev.get("n", 0) + 1
        return keep(m)

    bad = rewrite(short_log, tmp_path / "dup.mcap", duplicate)
    work = tmp_path / "W"
    episode = ingest(bad, work)
    with pytest.raises(StampError) as err:
        stage("align", episode, work)
    one_line(str(err.value), "joint_state.parquet", "/joint_states", "rows 19 and 20", "same stamp_ns")
    assert_no_partial_output(work, episode, "align")


def _drop_window(log: Path, dst: Path, prefixes: tuple[str, ...], lo: int, hi: int) -> Path:
    """Remove every message of the topics starting with ``prefixes`` whose header stamp is in [lo, hi]."""

    def drop(m: Message) -> Out:
        if m.topic.startswith(prefixes) and hasattr(m.msg, "header"):
            if lo <= rosmsg.stamp_ns(m.msg.header.stamp) <= hi:
                return []
        return keep(m)

    return rewrite(log, dst, drop)


def test_camera_gap_longer_than_the_tolerance(
    short_log: Path, short_work: tuple[Path, str], tmp_path: Path
) -> None:
    """A wrist camera silent for 400 ms: those frames are flagged, not an error; the others unchanged."""
    t = head_stamps(short_log)
    lo, hi = int(t[8]), int(t[8] + 400_000_000)
    bad = _drop_window(short_log, tmp_path / "wristgap.mcap", ("/left_wrist/", "/sim/left_wrist/"), lo, hi)
    work = tmp_path / "W"
    episode = ingest(bad, work)
    stats = stage("align", episode, work)
    frames = pq.read_table(work / "episodes" / episode / "align" / "frames.parquet").to_pydict()
    good = pq.read_table(short_work[0] / "episodes" / short_work[1] / "align" / "frames.parquet").to_pydict()
    assert frames["stamp_ns"] == good["stamp_ns"]  # the reference is untouched: same rows
    tol = int(round(stats["tolerance_ms"] * 1e6))
    stamps = np.array(frames["stamp_ns"])
    inside = (stamps > lo + tol) & (stamps < hi - tol)
    near = (stamps >= lo - tol) & (stamps <= hi + tol)
    assert inside.sum() >= 10
    lw = np.array(frames["left_wrist.rgb.valid"])
    assert not lw[inside].any() and not np.array(frames["valid"])[inside].any()
    assert all(frames["left_wrist.rgb.row"][i] is None for i in np.flatnonzero(inside))
    # outside the gap (and its tolerance) nothing changed; other cameras are not affected anywhere
    np.testing.assert_array_equal(lw[~near], np.array(good["left_wrist.rgb.valid"])[~near])
    np.testing.assert_array_equal(frames["right_wrist.rgb.valid"], good["right_wrist.rgb.valid"])


def test_reference_camera_gap_is_reported(short_log: Path, tmp_path: Path) -> None:
    t = head_stamps(short_log)
    lo, hi = int(t[8]) + 1, int(t[8] + 400_000_000)
    bad = _drop_window(short_log, tmp_path / "headgap.mcap", ("/head/", "/sim/head/", "/sim/truth/"), lo, hi)
    work = tmp_path / "W"
    episode = ingest(bad, work)
    stats = stage("align", episode, work)
    report = json.loads((work / "episodes" / episode / "align" / "report.json").read_text())
    removed = int(((t >= lo) & (t <= hi)).sum())
    assert report["frames"] == len(t) - removed
    gap = int(t[t > hi][0] - t[8])
    expected = round(gap / np.median(np.diff(t))) - 1  # what was removed plus the simulator's own drops there
    assert removed <= expected <= removed + 2
    gaps = [w for w in report["warnings"] if "reference camera has no frame" in w]
    assert len(gaps) == 1 and stats["warnings"] >= 1
    one_line(
        gaps[0],
        "/head/color/image_raw/compressed",
        f"{gap / 1e6:.3f} ms after frame 8",
        f"about {expected} frames missing",
    )


# ------------------------------------------------------------------------------------------ robot model


def test_log_joint_names_do_not_match_the_urdf(short_log: Path, tmp_path: Path) -> None:
    def rename(m: Message) -> Out:
        if m.topic in ("/joint_states", "/joint_commands"):
            m.msg.name = [n.replace("left_joint", "l_arm_joint") for n in m.msg.name]
        return keep(m)

    bad = rewrite(short_log, tmp_path / "names.mcap", rename)
    work = tmp_path / "W"
    episode = ingest(bad, work)
    with pytest.raises(AlignmentError) as err:
        stage("align", episode, work)
    one_line(str(err.value), "joint_state.parquet", "/joint_states", "'left_joint1'", "[robot] joints")
    assert_no_partial_output(work, episode, "align")


def _graph_copy(short_work: tuple[Path, str], tmp_path: Path) -> tuple[Path, str]:
    work = tmp_path / "W"
    shutil.copytree(short_work[0], work)
    return work, short_work[1]


def test_config_joint_missing_from_the_urdf(short_work: tuple[Path, str], tmp_path: Path) -> None:
    work, episode = _graph_copy(short_work, tmp_path)
    cfg = load_pipeline(PIPELINE)
    joints = tuple("left_elbow" if j == "left_joint4" else j for j in cfg.robot.joints)
    cfg = dataclasses.replace(cfg, robot=dataclasses.replace(cfg.robot, joints=joints))
    with pytest.raises(RobotModelError) as err:
        stage("graph", episode, work, cfg)
    one_line(str(err.value), "bimanual_panda.urdf", "'left_elbow'")
    assert_no_partial_output(work, episode, "graph")


def test_urdf_missing_the_end_effector_link(short_work: tuple[Path, str], tmp_path: Path) -> None:
    work, episode = _graph_copy(short_work, tmp_path)
    cfg = load_pipeline(PIPELINE)
    urdf = tmp_path / "robot.urdf"
    urdf.write_text(cfg.robot.urdf.read_text().replace('"right_tcp"', '"right_tool"'))
    cfg = dataclasses.replace(cfg, robot=dataclasses.replace(cfg.robot, urdf=urdf))
    with pytest.raises(RobotModelError) as err:
        stage("graph", episode, work, cfg)
    one_line(str(err.value), str(urdf), "right_tcp")
    assert_no_partial_output(work, episode, "graph")


# ------------------------------------------------------------------------------------------ depth


def _zero_depth(log: Path, dst: Path, which: Callable[[int], bool]) -> Path:
    seen = {"n": 0}

    def zero(m: Message) -> Out:
        if m.topic == "/head/depth/image_raw":
            if which(seen["n"]):
                m.msg.data = np.zeros_like(np.asarray(m.msg.data))
            seen["n"] += 1
        return keep(m)

    return rewrite(log, dst, zero)


def test_all_zero_depth_image_flags_its_nodes(short_log: Path, tmp_path: Path) -> None:
    bad = _zero_depth(short_log, tmp_path / "zero5.mcap", lambda i: 10 <= i < 15)
    work = tmp_path / "W"
    # per-frame nodes (temporal = "none"): the causal tracker would carry them through, flagged predicted
    toml = tmp_path / "none.toml"
    toml.write_text(pipeline_text().replace('depth = "centroid"', 'depth = "centroid"\ntemporal = "none"'))
    cfg = load_pipeline(toml)
    episode = ingest(bad, work, cfg)
    stage("align", episode, work, cfg)
    stats = stage("graph", episode, work, cfg)
    assert stats["frames_zero_depth"] == 5
    frames = (
        pq.read_table(work / "episodes" / episode / "align" / "frames.parquet", columns=["head.depth.row"])
        .column(0)
        .to_pylist()
    )
    graph = pq.read_table(work / "episodes" / episode / "graph" / "graph.parquet").to_pylist()
    zeroed = [f for f, r in enumerate(frames) if r is not None and 10 <= r < 15]
    assert len(zeroed) == 5
    for f, g in enumerate(graph):
        objects = [i for i, t in enumerate(g["node_types"]) if t == "object"]
        if f in zeroed:
            assert objects, f"frame {f}: the sim detector still sees the objects"
            for i in objects:
                assert not g["node_valid"][i] and np.isnan(g["node_positions"][i]).all()
                assert "depth" in g["node_reason"][i]
            assert all(not d["valid"] and "depth" in d["reason"] for d in g["detections"])
        elif objects:
            assert any(g["node_valid"][i] for i in objects), f"frame {f} has no valid object node"


def test_depth_zero_in_every_frame_is_an_error(short_log: Path, tmp_path: Path) -> None:
    bad = _zero_depth(short_log, tmp_path / "zeroall.mcap", lambda i: True)
    work = tmp_path / "W"
    episode = ingest(bad, work)
    stage("align", episode, work)
    with pytest.raises(GeometryError) as err:
        stage("graph", episode, work)
    one_line(str(err.value), "head.depth.parquet", "'head'", "/head/depth/image_raw", "depth_scale")
    assert_no_partial_output(work, episode, "graph")


# ------------------------------------------------------------------------------------------ the pipeline TOML


def _toml(tmp_path: Path, edit: Callable[[str], str]) -> Path:
    text = pipeline_text()
    path = tmp_path / "p.toml"
    path.write_text(edit(text))
    return path


@pytest.mark.parametrize(
    ("edit", "names"),
    [
        (
            lambda s: s.replace("state_max_gap_ms = 20.0", "state_max_gap_ms = 20.0\nstate_max_gap = 5"),
            ["[align] state_max_gap", "unknown key", "state_max_gap_ms"],
        ),
        (lambda s: s.replace("delta_t = 30", 'delta_t = "thirty"'), ["[cot] delta_t", "integer", "thirty"]),
    ],
    ids=["unknown-key", "wrong-type"],
)
def test_pipeline_toml_mistakes(edit: Callable[[str], str], names: list[str], tmp_path: Path) -> None:
    toml = _toml(tmp_path, edit)
    with pytest.raises(ConfigError) as err:
        load_pipeline(toml)
    one_line(str(err.value), str(toml), *names)


def test_pipeline_toml_through_the_cli(short_log: Path, tmp_path: Path) -> None:
    """The CLI: unknown key and a missing file, exit 2, one line, nothing written."""
    toml = _toml(tmp_path, lambda s: s.replace("[graph]\n", "[graph]\ndetectr = 'sim'\n"))
    res = cli("run", short_log, "--pipeline", toml, "--work", tmp_path / "W", "--out", tmp_path / "S")
    assert_cli_error(res, str(toml), "[graph] detectr", "did you mean 'detector'")
    missing = tmp_path / "nope.toml"
    res = cli("run", short_log, "--pipeline", missing, "--work", tmp_path / "W", "--out", tmp_path / "S")
    assert_cli_error(res, str(missing), "not found")
    assert not (tmp_path / "W").exists() and not (tmp_path / "S").exists()


def test_every_error_is_an_annotator_error_with_exit_code_2() -> None:
    for cls in (ConfigError, TopicError, StampError, AlignmentError, RobotModelError, GeometryError):
        assert issubclass(cls, AnnotatorError) and cls("x\n y").exit_code == 2 and str(cls("x\n y")) == "x y"
