"""``annotate inspect`` (issue #14): every log the project reads, its numbers, and a pipeline draft that
runs to valid shards once the URDF and the task are filled in."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT, pipeline_for
from rosbags.rosbag2 import StoragePlugin
from test_oddlogs import DATA, PRE_FUERTE_JOINT_STATE, _write_per_message_zstd, _write_ros1

from annotator import rosmsg
from annotator.config import load_pipeline
from annotator.errors import ConfigError
from annotator.inspect import render, survey_log
from annotator.pipeline_draft import camera_name, draft_pipeline
from annotator.sim.writers import open_log_writer
from annotator.sources import open_log

REALDATA_LOGS = ROOT / "tests" / "data" / "realdata" / "logs"  # vendored copies of ../shared/realdata/logs


def annotate(*args: str | Path, timeout: int = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "annotator.cli", *map(str, args)],
        cwd=ROOT,
        env={**os.environ, "MUJOCO_GL": "egl"},
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def quirky_logs(root: Path) -> list[Path]:
    """The odd logs of test_oddlogs, written again: a pre-Fuerte ROS 1 bag, per-message zstd rosbag2
    (both storages) and its bare MCAP, and the vendored talker bags."""
    root.mkdir(parents=True, exist_ok=True)
    logs = [root / "pr2.bag"]
    _write_ros1(logs[0], PRE_FUERTE_JOINT_STATE)
    for storage in (StoragePlugin.SQLITE3, StoragePlugin.MCAP):
        bag = root / f"zstd_{storage.name.lower()}"
        _write_per_message_zstd(bag, storage)
        logs.append(bag)
    logs.append(next((root / "zstd_mcap").glob("*.mcap")))
    logs += [DATA / "rosbag2_talker_sqlite3", DATA / "rosbag2_talker_mcap"]
    return logs


def _check_printed(res: subprocess.CompletedProcess[str], logs: list[Path]) -> None:
    assert res.returncode == 0, res.stdout + res.stderr
    for log in logs:
        assert f"{log}: " in res.stdout
        with open_log(log) as src:
            for topic in src.topics():
                assert f"  {topic} " in res.stdout, (log, topic)


def test_inspect_reads_the_quirky_logs(tmp_path: Path) -> None:
    logs = quirky_logs(tmp_path)
    res = annotate("inspect", *logs)
    _check_printed(res, logs)
    assert "/joint_states  sensor_msgs/msg/JointState  5" in res.stdout  # the pre-Fuerte bag, all read
    assert res.stdout.count("  /topic             std_msgs/msg/String                10 ") == 2


def test_inspect_prints_every_realdata_log() -> None:
    logs = sorted(REALDATA_LOGS.iterdir())
    res = annotate("inspect", *logs)
    _check_printed(res, logs)
    # the RealSense quirks are shown: trailing bytes, epoch header stamps over log time from 0
    assert "carry bytes beyond their definition" in res.stdout
    assert "640x480 mono16" in res.stdout and "640x480 rgb8" in res.stdout and "fx=388.2" in res.stdout


def test_survey_numbers(tmp_path: Path) -> None:
    """Counts, rates, first/last stamps on both clocks, the offset and image sizes of a written log."""
    log = tmp_path / "rig.mcap"
    import cv2

    ok, buf = cv2.imencode(".jpg", np.full((48, 64, 3), 90, dtype=np.uint8))
    assert ok
    t0 = 1_700_000_000_000_000_000
    with open_log_writer(log, "mcap") as w:
        for i in range(10):  # 10 Hz colour, header 25 ms behind log time
            t = t0 + i * 100_000_000
            w.write("/cam/color/image_raw/compressed", "sensor_msgs/msg/CompressedImage", t,
                    rosmsg.compressed_image(t - 25_000_000, "cam_optical", "jpeg", buf.tobytes()))
            w.write("/cam/depth/image_raw", "sensor_msgs/msg/Image", t + 1,
                    rosmsg.image(t - 25_000_000, "cam_optical", "16UC1", np.ones((24, 32), np.uint16)))
        for i in range(51):  # 50 Hz joints, header stamps = log time
            t = t0 + i * 20_000_000
            w.write("/joint_states", "sensor_msgs/msg/JointState", t,
                    rosmsg.joint_state(t, ["a", "b", "b_mimic"], [0.01 * i, -0.02 * i, -0.02 * i]))
    s = survey_log(log)
    cam = s.topic("/cam/color/image_raw/compressed")
    depth = s.topic("/cam/depth/image_raw")
    js = s.topic("/joint_states")
    assert cam is not None and depth is not None and js is not None
    assert (cam.count, cam.read, cam.image, cam.frame_id) == (10, 10, "jpeg 64x48", "cam_optical")
    assert cam.rate_hz == pytest.approx(10.0)
    assert (cam.first_log_ns, cam.last_log_ns) == (t0, t0 + 900_000_000)
    assert (cam.first_stamp_ns, cam.last_stamp_ns) == (t0 - 25_000_000, t0 + 875_000_000)
    assert cam.offset_ns == -25_000_000 and depth.offset_ns == -25_000_001
    assert depth.image == "32x24 16UC1"
    assert js.rate_hz == pytest.approx(50.0) and js.offset_ns == 0
    assert js.joint_names == ("a", "b", "b_mimic") and js.repeats == (("b_mimic", "b"),)
    text = render(s)
    assert "jpeg 64x48" in text and "-25.0" in text and "b_mimic only repeats b" in text
    draft = draft_pipeline([s])
    assert '[cameras.cam]' in draft and 'depth = "/cam/depth/image_raw"' in draft
    assert 'joints = [\n  "a", "b"\n]' in draft and "b_mimic" in draft.split("joints = [")[0]
    assert "state_max_gap_ms = 60.0" in draft  # three 20 ms periods


def test_camera_names_from_topic_prefixes() -> None:
    assert camera_name("/head/color/image_raw/compressed") == "head"
    assert camera_name("/head/depth/image_raw") == "head"
    assert camera_name("/left_wrist/color/camera_info") == "left_wrist"
    assert camera_name("/device_0/sensor_1/Color_0/image/data") == "device_0"
    assert camera_name("/device_0/sensor_0/Depth_0/info/camera_info") == "device_0"
    assert camera_name("/camera/aligned_depth_to_color/image_raw") == "camera"
    assert camera_name("/image") == "camera" and camera_name("compressed_image") == "camera"


def test_bad_log_and_existing_draft_are_one_line_errors(tmp_path: Path) -> None:
    good = tmp_path / "good.bag"
    _write_ros1(good, PRE_FUERTE_JOINT_STATE, n=2)
    bad = tmp_path / "bad.mcap"
    bad.write_text("not a log\n")
    res = annotate("inspect", bad, good, "--pipeline-draft", tmp_path / "d.toml")
    assert res.returncode == 2
    assert f"{good}: rosbag1" in res.stdout and f"{bad}: cannot be read" in res.stdout
    assert res.stderr.strip().count("\n") == 0 and "not a log" in res.stderr
    assert not (tmp_path / "d.toml").exists()  # nothing half-written
    existing = tmp_path / "mine.toml"
    existing.write_text("keep me\n")
    res = annotate("inspect", good, "--pipeline-draft", existing)
    assert res.returncode == 2 and "already exists" in res.stderr and existing.read_text() == "keep me\n"
    res = annotate("inspect", good, "--pipeline-draft", existing / "draft.toml")  # under a file
    assert res.returncode == 2 and "cannot write the pipeline draft" in res.stderr, res.stderr


def fill_draft(draft: str, urdf: Path, task_pipeline: Path) -> str:
    """What a user fills in: the URDF path, [graph] classes and the [cot] section (the draft's last)."""
    task = load_pipeline(task_pipeline)
    src = task_pipeline.read_text()
    cot = src[src.index("[cot]") :].split("\n[", 1)[0]
    assert 'urdf = "TODO.urdf"' in draft and "\nclasses = []  # TODO" in draft
    text = draft.replace('urdf = "TODO.urdf"', f"urdf = {json.dumps(str(urdf))}")
    text = text.replace("\nclasses = []", "\nclasses = [" + ", ".join(f'"{c}"' for c in task.graph.classes) + "]")
    return text[: text.index("\n[cot]\n")] + "\n" + cot + "\n"


def test_draft_of_a_simulated_log_runs_to_valid_shards(sim_log: Callable[..., Path], tmp_path: Path) -> None:
    log = sim_log()
    draft_path = tmp_path / "draft.toml"
    res = annotate("inspect", log, "--pipeline-draft", draft_path)
    assert res.returncode == 0, res.stdout + res.stderr
    draft = draft_path.read_text()
    assert draft.count("# GUESS") >= 10 and "# TODO" in draft
    # as drafted, the pipeline names its missing URDF
    with pytest.raises(ConfigError, match=r"\[robot\] urdf: file not found"):
        load_pipeline(draft_path)
    urdf = ROOT / "sample_data" / "robots" / "bimanual_panda" / "bimanual_panda.urdf"
    filled = tmp_path / "filled.toml"
    filled.write_text(fill_draft(draft, urdf, pipeline_for("food_preparation")))
    cfg = load_pipeline(filled)
    assert set(cfg.cameras) == {"head", "left_wrist", "right_wrist"}
    assert cfg.graph.detector == "sim" and cfg.graph.camera == cfg.align.reference == "head"
    assert len(cfg.robot.joints) == 16 and not any(j.endswith("finger_joint2") for j in cfg.robot.joints)
    run = annotate("run", log, "--pipeline", filled, "--work", tmp_path / "W", "--out", tmp_path / "S", "--workers", "1")
    assert run.returncode == 0, run.stdout + run.stderr
    assert "frames=" in run.stdout and "failed    0" in run.stdout
    val = annotate("validate", tmp_path / "S")
    assert val.returncode == 0 and ": ok" in val.stdout, val.stdout + val.stderr


@pytest.mark.parametrize("fmt", ["rosbag1", "rosbag2"])
def test_the_draft_does_not_depend_on_the_log_format(
    sim_log: Callable[..., Path], tmp_path: Path, fmt: str
) -> None:
    urdf = ROOT / "sample_data" / "robots" / "bimanual_panda" / "bimanual_panda.urdf"
    cfgs = []
    for i, log in enumerate((sim_log(), sim_log(fmt=fmt))):
        s = survey_log(log)
        path = tmp_path / f"d{i}.toml"
        path.write_text(fill_draft(draft_pipeline([s]), urdf, pipeline_for("food_preparation")))
        cfgs.append(load_pipeline(path))
    mcap, other = cfgs
    assert other.cameras == mcap.cameras and other.streams == mcap.streams and other.graph == mcap.graph
    assert other.robot.end_effectors == mcap.robot.end_effectors == ("left_hand", "right_hand")
    assert other.robot.base_frame == "base_link" and other.align.reference == "head"
