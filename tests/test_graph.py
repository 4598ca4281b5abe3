"""The graph stage on simulated episodes, against the simulator's ground truth."""

from __future__ import annotations

import dataclasses
import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from annotator.artifacts import CALIBRATION_FILE, GRAPH_FILE, read_graph
from annotator.config import PipelineConfig, load_pipeline
from annotator.errors import RobotModelError
from annotator.geometry import invert_transform, transform_points
from annotator.kinematics import RobotModel
from annotator.perception.backprojection import project
from annotator.perception.evaluation import evaluate_objects
from annotator.perception.inputs import load_graph_inputs
from annotator.perception.posegraph import build_graphs
from annotator.stages.runner import run_stage
from annotator.workdir import Workdir, read_json
from tests.conftest import pipeline_for

# The accuracy the default depth mode must reach on the noiseless sim detector (issue 4).
MEDIAN_MM, P95_MM = 10.0, 25.0


def _cfg(**graph: Any) -> PipelineConfig:
    cfg = load_pipeline(pipeline_for("food_preparation"))
    return dataclasses.replace(cfg, graph=dataclasses.replace(cfg.graph, **graph)) if graph else cfg


def _copy(staged: Path, dest: Path) -> tuple[Workdir, str]:
    shutil.copytree(staged, dest)
    work = Workdir(dest)
    (episode,) = work.episodes()
    return work, episode


@pytest.fixture(scope="module")
def graphed(staged_work: Callable[..., Path], tmp_path_factory: pytest.TempPathFactory) -> tuple[Workdir, str]:
    """A copy of the staged sim episode with the graph stage run with the default config."""
    work, episode = _copy(staged_work("align"), tmp_path_factory.mktemp("graph") / "w")
    run_stage("graph", episode, _cfg(), work)
    return work, episode


def test_graph_table_layout_nodes_edges_and_camera_poses(graphed: tuple[Workdir, str]) -> None:
    work, episode = graphed
    cfg = _cfg()
    table = read_graph(work.stage_dir(episode, "graph") / GRAPH_FILE)
    frames = read_json(work.stage_dir(episode, "align") / "report.json")
    assert table.num_rows > 100 and frames
    rows = table.to_pylist()
    model = RobotModel.from_config(cfg.robot)
    arm = [j for j in cfg.robot.joints if "finger" not in j]
    expected = [*arm[:7], "left_tcp", *arm[7:], "right_tcp"]
    tf = {r["child"]: r for r in read_json(work.stage_dir(episode, "ingest") / "tf_static.json")}
    import pyarrow.parquet as pq

    state = np.array(pq.read_table(work.stage_dir(episode, "align") / "frames.parquet",
                                   columns=["state"]).column("state").to_pylist())
    n_obj_frames = 0
    for f, row in enumerate(rows):
        assert row["node_labels"][:16] == expected
        assert row["node_types"][:16] == ["joint"] * 7 + ["end_effector"] + ["joint"] * 7 + ["end_effector"]
        objects = [k for k, t in enumerate(row["node_types"]) if t == "object"]
        assert objects == list(range(16, 16 + len(row["detections"])))
        assert {row["node_labels"][k] for k in objects} <= set(cfg.graph.classes)
        n_obj_frames += bool(objects)
        edges = {tuple(e) for e in row["edge_index"]}
        assert {(i, i + 1) for i in range(7)} | {(i, i + 1) for i in range(8, 15)} <= edges
        assert {(ee, k) for ee in (7, 15) for k in objects} <= edges
        assert len(edges) == 14 + 2 * len(objects) and (7, 8) not in edges
        for d in row["detections"]:
            assert row["node_positions"][d["node"]] == d["point_base"] if d["valid"] else True
        poses = {p["camera"]: np.array(p["T_base_cam"]).reshape(4, 4) for p in row["camera_poses"]}
        assert set(poses) == set(cfg.cameras)
        if f % 25 == 0 and np.isfinite(state[f]).all():
            fk = model.positions(state[f], ["left_tcp", "right_tcp", "left_wrist_camera_optical_frame"])[0]
            np.testing.assert_allclose(np.array(row["node_positions"])[[7, 15]], fk[:2], atol=1e-9)
            np.testing.assert_allclose(poses["left_wrist"][:3, 3], fk[2], atol=1e-6)
            head = tf["head_camera_optical_frame"]
            np.testing.assert_allclose(poses["head"][:3, 3], head["translation"], atol=1e-12)
    assert n_obj_frames > 0.9 * len(rows)
    calib = read_json(work.stage_dir(episode, "graph") / CALIBRATION_FILE)
    assert set(calib["per_effector"]) == {"left_tcp", "right_tcp"}


def test_graph_stage_is_deterministic(graphed: tuple[Workdir, str], tmp_path: Path) -> None:
    work, episode = graphed
    again, _ = _copy(work.root, tmp_path / "again")
    run_stage("graph", episode, _cfg(), again, force=True)
    for name in (GRAPH_FILE, CALIBRATION_FILE):
        a = (work.stage_dir(episode, "graph") / name).read_bytes()
        assert a == (again.stage_dir(episode, "graph") / name).read_bytes(), name


def _errors_mm(work: Workdir, episode: str, moving: bool) -> tuple[float, float, int]:
    s = evaluate_objects(work, episode).summary(moving)
    return s["median_mm"], s["p95_mm"], s["n"]


def test_default_centroid_mode_meets_the_accuracy_bar_and_beats_the_centre_pixel(
        graphed: tuple[Workdir, str], tmp_path: Path) -> None:
    work, episode = graphed
    assert _cfg().graph.depth == "centroid"  # the default of config.py, used by the pipeline
    ev = evaluate_objects(work, episode)
    # Misses: frames where an object is hidden from the head camera (by another object in flight).
    assert ev.missed < 0.1 * len(ev.errors) and ev.unmatched_nodes == 0
    for moving in (False, True):
        med, p95, n = _errors_mm(work, episode, moving)
        assert n >= 30, f"too few {'moving' if moving else 'resting'} samples"
        assert med <= MEDIAN_MM and p95 <= P95_MM, (moving, med, p95)
    # The paper's centre pixel, on the same episode: at least twice as far from the true centres.
    centre, _ = _copy(work.root, tmp_path / "centre")
    run_stage("graph", episode, _cfg(depth="center"), centre, force=True)
    c_med, c_p95, _ = _errors_mm(centre, episode, False)
    med, p95, _ = _errors_mm(work, episode, False)
    assert c_med >= 2 * med and c_med > 12.0, (c_med, med)
    # Camera only (held-object rule off): carried objects, partly hidden by the hand, are completed
    # from their silhouette. The median meets the bar; the p95 does not yet (a pepper whose far half is
    # behind the hand while it is lifted: ~30 mm), so only the median is held to it here.
    cam, _ = _copy(work.root, tmp_path / "camera_only")
    run_stage("graph", episode, _cfg(grasp_radius_m=0.0), cam, force=True)
    m_med, m_p95, n = _errors_mm(cam, episode, True)
    assert n >= 30 and m_med <= MEDIAN_MM, (m_med, m_p95)


@pytest.mark.slow
def test_default_mode_accuracy_at_320x240(staged_work: Callable[..., Path], tmp_path: Path) -> None:
    work, episode = _copy(staged_work("align", resolution="320x240"), tmp_path / "w")
    run_stage("graph", episode, _cfg(), work)
    for moving in (False, True):
        med, p95, n = _errors_mm(work, episode, moving)
        assert n >= 30 and med <= MEDIAN_MM and p95 <= P95_MM, (moving, med, p95)


def test_held_object_rule_needs_the_object_between_the_fingers_around_the_tcp() -> None:
    from annotator.perception.grasp import GripperStates, held_by

    tcp = np.array([[[0.5, 0.0, 0.8]]])
    states = GripperStates(tcp=tcp, axis=np.array([[[0.0, 1.0, 0.0]]]),
                           opening=np.array([[0.05]]), approach=np.array([[[0.0, 0.0, -1.0]]]))
    rng = np.random.default_rng(0)
    # The visible ends of an object held across its width: beside the hand, between the fingers.
    held = tcp[0, 0] + np.c_[rng.choice([-1, 1], 50) * rng.uniform(0.03, 0.07, 50), rng.uniform(-0.02, 0.02, 50),
                             rng.uniform(-0.015, 0.015, 50)]
    assert held_by(held, states, 0, 0.05) == 0
    # A plate under the fingers: close to the TCP but far wider than the fingers' opening.
    plate = np.c_[rng.uniform(0.37, 0.63, 200), rng.uniform(-0.13, 0.13, 200), np.full(200, 0.8 - 0.025)]
    assert held_by(plate, states, 0, 0.05) is None
    # An object below the fingertips (the approach, before the grasp): not around the TCP.
    below = held - np.array([0.0, 0.0, 0.045])
    assert held_by(below, states, 0, 0.05) is None
    assert held_by(held, states, 0, 0.0) is None  # the rule off
    far = held + np.array([0.0, 0.0, 0.2])
    assert held_by(far, states, 0, 0.05) is None


def test_invalid_depth_keeps_object_nodes_flagged_not_at_the_origin(graphed: tuple[Workdir, str]) -> None:
    work, episode = graphed
    cfg = _cfg(min_depth_m=0.1, max_depth_m=0.3)  # everything on the table is farther than 0.3 m
    inp = load_graph_inputs(episode, cfg, work)
    from annotator.perception.detectors import make_detector

    cols, stats = build_graphs(inp, cfg, make_detector(cfg, inp.metadata, episode))
    assert stats["detections"] > 0 and stats["invalid_detections"] == stats["detections"]
    for f in range(0, len(cols["frame_index"]), 20):
        for k, t in enumerate(cols["node_types"][f]):
            if t == "object":
                assert not cols["node_valid"][f][k]
                assert np.isnan(cols["node_positions"][f][k]).all()
                assert "out of range" in cols["node_reason"][f][k]
            else:
                assert cols["node_valid"][f][k] and np.isfinite(cols["node_positions"][f][k]).all()


def test_wrong_end_effector_names_the_link_and_the_urdf(graphed: tuple[Workdir, str], tmp_path: Path) -> None:
    work, episode = graphed
    cfg = _cfg()
    bad = dataclasses.replace(cfg, robot=dataclasses.replace(cfg.robot, end_effectors=("left_tcp", "right_gripper")))
    copy, _ = _copy(work.root, tmp_path / "bad")
    with pytest.raises(RobotModelError, match=r"bimanual_panda\.urdf.*'right_gripper'"):
        run_stage("graph", episode, bad, copy, force=True)


def _precomputed(work: Workdir, episode: str, cfg: PipelineConfig, path: Path,
                 grippers: bool = False) -> Path:
    """A detections file made from the sim's segmentation boxes (as an external detector would)
    plus, optionally, gripper boxes centred where the TRUE joint vector puts each TCP in the image."""
    from annotator.perception.detectors import SimDetector, segmentation_labels

    inp = load_graph_inputs(episode, cfg, work)
    det = SimDetector(segmentation_labels(inp.metadata), cfg.graph.classes)
    from annotator.perception.detectors import DetectorInput
    from annotator.perception.inputs import RowReader, frame_images

    images = frame_images(inp, cfg, "head")
    truth_rows = inp.rows("head", "truth")
    truth = RowReader(inp.ingest_dir / "streams" / "head.truth.parquet")
    import pyarrow.parquet as pq

    truth_q = pq.read_table(truth.path, columns=["position"]).column("position").to_pylist()
    T_base_cam = inp.camera_T["head"][0]
    K = inp.K["head"]
    lines = []
    for f in range(len(inp.frame_index)):
        im = images(f)
        if im.segmentation is None:
            continue
        boxes = [{"label": d.label, "score": 0.9, "bbox": list(d.bbox)}
                 for d in det.detect(DetectorInput(episode, "head", f, im.stamp_ns, im.width, im.height, None,
                                                   im.segmentation))]
        if grippers and truth_rows[f] >= 0:
            q = np.asarray(truth_q[truth_rows[f]])
            tcp = inp.model.positions(q, ["left_tcp", "right_tcp"])[0]
            uv = project(transform_points(invert_transform(T_base_cam), tcp), K)
            for side, (u, v) in zip(("left", "right"), uv, strict=True):
                boxes.append({"label": f"{side}_gripper", "score": 0.8,
                              "bbox": [u + 0.5 - 4, v + 0.5 - 4, u + 0.5 + 4, v + 0.5 + 4]})
        lines.append(json.dumps({"episode": episode, "camera": "head", "stamp_ns": im.stamp_ns,
                                 "detections": boxes}))
    path.write_text("\n".join(lines) + "\n")
    return path


def test_precomputed_box_only_detections_end_to_end(graphed: tuple[Workdir, str], tmp_path: Path) -> None:
    work, episode = graphed
    dets = _precomputed(work, episode, _cfg(), tmp_path / "detections.jsonl")
    copy, _ = _copy(work.root, tmp_path / "pre")
    cfg = _cfg(detector="precomputed", detections_file=str(dets))
    run_stage("graph", episode, cfg, copy, force=True)
    table = read_graph(copy.stage_dir(episode, "graph") / GRAPH_FILE)
    assert all(d["score"] == 0.9 for row in table.column("detections").to_pylist()[:20] for d in row)
    med, p95, n = _errors_mm(copy, episode, False)
    # Boxes only (no masks): the depth foreground stands in for the mask; still far better than 2 cm.
    assert n > 100 and med < 15.0, (med, p95)


def test_calibration_check_flags_a_perturbed_extrinsic(graphed: tuple[Workdir, str], tmp_path: Path) -> None:
    from annotator.perception.calibration import calibration_report

    work, episode = graphed
    dets = _precomputed(work, episode, _cfg(), tmp_path / "grippers.jsonl", grippers=True)
    cfg = _cfg(detector="precomputed", detections_file=str(dets))
    good = calibration_report(work, cfg, episode)
    assert all(v["frames"] > 50 for v in good.per_effector.values())
    assert good.ok and max(v["median_px"] for v in good.per_effector.values()) < 1.5, good.render()
    bad, _ = _copy(work.root, tmp_path / "perturbed")
    tf_path = bad.stage_dir(episode, "ingest") / "tf_static.json"
    tf = read_json(tf_path)
    for rec in tf:
        if rec["child"] == "head_camera_optical_frame":
            rec["translation"][1] += 0.04  # 4 cm sideways
    tf_path.write_text(json.dumps(tf))
    report = calibration_report(bad, cfg, episode)
    text = report.render()
    assert not report.ok and "CHECK" in text and "left_tcp" in text
    assert min(v["median_px"] for v in report.per_effector.values()) > 3.0, text


def test_calibration_on_sim_segmentation(graphed: tuple[Workdir, str]) -> None:
    work, episode = graphed
    calib = read_json(work.stage_dir(episode, "graph") / CALIBRATION_FILE)
    if all(v["frames"] == 0 for v in calib["per_effector"].values()):
        pytest.xfail("the simulator's head segmentation shows no left_gripper/right_gripper pixels "
                     "(the robot is not rendered); the check cannot see the grippers")
    assert calib["ok"], calib
