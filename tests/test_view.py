"""``annotate view``: recordings written to .rrd and read back with rerun.chunk.RrdReader.

A synthetic episode (numpy arrays, cv2 JPEGs, a real third-party URDF) checks every logging function
exactly; a simulated episode staged through the real pipeline checks the work-folder and shard
readers against the graph stage's own values.
"""

from __future__ import annotations

import json
import math
import shutil
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pytest

from annotator.errors import AnnotatorError
from annotator.view import ViewError, ViewOptions, open_recording, view_episode
from annotator.view.model import (
    AlignSeries,
    CameraView,
    CotView,
    EpisodeView,
    GraphFrame,
    GraphView,
    JointSeries,
)
from annotator.view.record import record_episode
from annotator.view.timelines import CLOCK_TIMELINE, FRAME_TIMELINE
from tests.conftest import REALDATA

WX200 = REALDATA / "robots" / "interbotix_xsarm" / "wx200.urdf"


# ------------------------------------------------------------------------------------ reading back


def read_rrd(path: Path) -> dict[str, list[pa.RecordBatch]]:
    from rerun.chunk import RrdReader

    out: dict[str, list[pa.RecordBatch]] = defaultdict(list)
    for chunk in RrdReader(path).stream():
        out[chunk.entity_path].append(chunk.to_record_batch())
    return out


def by_frame(batches: list[pa.RecordBatch], component: str) -> dict[int, Any]:
    """frame_index -> the component's value, over the temporal rows that carry it."""
    out: dict[int, Any] = {}
    for rb in batches:
        if component in rb.schema.names and FRAME_TIMELINE in rb.schema.names:
            for f, v in zip(
                rb.column(FRAME_TIMELINE).to_pylist(), rb.column(component).to_pylist(), strict=True
            ):
                out[int(f)] = v
    return out


def static_value(batches: list[pa.RecordBatch], component: str) -> Any:
    for rb in batches:
        if (
            component in rb.schema.names
            and FRAME_TIMELINE not in rb.schema.names
            and CLOCK_TIMELINE not in rb.schema.names
        ):
            return rb.column(component).to_pylist()[0]
    raise AssertionError(f"no static {component}")


def temporal_rows(batches: list[pa.RecordBatch]) -> int:
    return sum(rb.num_rows for rb in batches if CLOCK_TIMELINE in rb.schema.names)


def save(ep: EpisodeView, path: Path) -> dict[str, list[pa.RecordBatch]]:
    rec = open_recording(ep, ViewOptions(work=path.parent, save=path), save_to=path)
    record_episode(rec, ep)
    rec.flush()
    rec.disconnect()
    return read_rrd(path)


# ------------------------------------------------------------------------------------ synthetic


WX_JOINTS = ("waist", "shoulder", "elbow", "wrist_angle", "wrist_rotate", "left_finger")


def synthetic_episode(frames: int = 24) -> EpisodeView:
    import cv2

    rng = np.random.default_rng(7)
    fi = np.arange(frames, dtype=np.int64)
    stamps = 1_700_000_000_000_000_000 + fi * 33_333_333
    state = 0.4 * np.sin(fi[:, None] * 0.2 + np.arange(len(WX_JOINTS)))
    state[:, 5] = 0.015
    state[3] = np.nan  # an invalid frame: no robot pose there
    jpgs = tuple(bytes(cv2.imencode(".jpg", (rng.random((12, 16, 3)) * 255).astype(np.uint8))[1]) for _ in fi)
    K = np.array([[20.0, 0, 8], [0, 21.0, 6], [0, 0, 1]])
    T = np.tile(np.eye(4), (frames, 1, 1))
    T[:, :3, 3] = np.stack([0.1 + 0.01 * fi, np.zeros(frames), np.full(frames, 0.5)], axis=1)
    shown = fi[fi % 4 != 1]  # some frames dropped
    head = CameraView(
        "head",
        K,
        16,
        12,
        shown,
        tuple(jpgs[i] for i in shown),
        ("image/jpeg",) * len(shown),
        T_base_cam=T,
        depth_frames=shown,
        depth=tuple(np.full((12, 16), 700 + i, np.uint16) for i in shown),
        depth_meter=1000.0,
    )
    wrist = CameraView("left_wrist", K, 16, 12, fi, jpgs, ("image/jpeg",) * frames)
    graphs = []
    for f in fi:
        pos = np.array(
            [
                [0, 0, 0.1],
                [0, 0, 0.3],
                [0.2, 0, 0.3],
                [0.4, 0, 0.2 + 0.01 * f],
                [0.5, 0.1, 0.0],
                [0.5, -0.1, 0.02 * f],
            ]
        )
        bad = f % 5 == 0  # the pepper's depth is invalid: no position (NaN), as the graph stage stores it
        if bad:
            pos[5] = np.nan
        stale = f % 6 == 1  # a joint node kept at a stale position, flagged
        graphs.append(
            GraphFrame(
                pos,
                ("joint", "joint", "joint", "end_effector", "object", "object"),
                ("j1", "j2", "j3", "ee", "fish", "pepper"),
                np.array([not stale, 1, 1, 1, 1, not bad], bool),
                ("stale" if stale else "", "", "", "", "", "depth out of range" if bad else ""),
                np.array([[0, 1], [1, 2], [2, 3], [3, 4], [3, 5]], np.int32),
                (
                    {"label": "fish", "score": 0.9, "bbox": [1.0, 1.0, 5.0, 5.0], "valid": True},
                    {
                        "label": "pepper",
                        "score": 0.8,
                        "bbox": [8.0, 2.0, 12.0, 6.0],
                        "valid": not bad,
                        "reason": "depth",
                        "node": 5,
                    },
                ),
            )
        )
    records = []
    for f in fi:
        tp, tpp = min((f // 5) * 5 + 5, frames - 1), min(f + 5, frames - 1)
        records.append(
            {
                "frame_index": int(f),
                "future_frame": int(tp),
                "future_state_frame": int(tpp),
                "future_objects": [
                    {"label": "fish", "position": [0.5, 0.12, 0.01], "bbox": [1.0, 1.0, 5.0, 5.0]},
                    {"label": "egg", "position": None, "bbox": None},
                ],
                "future_state": {
                    "joint_names": list(WX_JOINTS),
                    "joints": [*(state[tpp] + 0.01).tolist()[:5], None],
                    "end_effectors": [{"arm": "left", "name": "ee", "position": [0.4, 0.0, 0.3]}],
                },
            }
        )
    return EpisodeView(
        episode="synthetic",
        source="memory",
        base_frame="wx200/base_link",
        joint_names=WX_JOINTS,
        frame_index=fi,
        stamp_ns=stamps,
        state=state,
        command=state + 0.01,
        frame_valid=fi % 7 != 0,
        cameras=(head, wrist),
        joint_streams=(
            JointSeries(
                "state",
                stamps[0] + np.arange(frames * 5) * 6_666_667,
                np.repeat(np.nan_to_num(state), 5, axis=0),
            ),
        ),
        alignment=(
            AlignSeries("left_wrist.rgb", np.where(fi % 4 == 1, np.nan, (fi - 12) * 1e6), fi % 4 != 1),
        ),
        graph=GraphView(fi.copy(), tuple(graphs)),
        cot=CotView(fi.copy(), tuple(f"SCENE: frame {f}" for f in fi), tuple(records)),
        align_report=json.dumps({"frames": frames}),
        delta_t=5,
        urdf=WX200,
        graph_camera="head",
        stages=("ingest", "align", "graph", "cot"),
    )


def test_synthetic_recording_round_trip(tmp_path: Path) -> None:
    ep = synthetic_episode()
    got = save(ep, tmp_path / "syn.rrd")
    F = ep.num_frames
    head = ep.cameras[0]
    # the encoded images are stored as they are, at the frames that have them, on both timelines
    rgb = by_frame(got["/world/cameras/head/image/rgb"], "EncodedImage:blob")
    assert sorted(rgb) == head.image_frames.tolist()
    assert all(bytes(rgb[int(f)][0]) == img for f, img in zip(head.image_frames, head.images, strict=True))
    assert temporal_rows(got["/world/cameras/left_wrist/image/rgb"]) == F
    for rb in got["/world/cameras/head/image/rgb"]:
        assert {FRAME_TIMELINE, CLOCK_TIMELINE} <= set(rb.schema.names)
        assert "log_time" not in rb.schema.names
        stamps = rb.column(CLOCK_TIMELINE).cast(pa.int64()).to_pylist()
        assert stamps == ep.stamp_ns[rb.column(FRAME_TIMELINE).to_pylist()].tolist()
    # the depth carries its metre scale, under the pinhole with the intrinsics
    meters = by_frame(got["/world/cameras/head/image/depth"], "DepthImage:meter")
    assert sorted(meters) == head.depth_frames.tolist() and set(np.ravel(list(meters.values()))) == {1000.0}
    K = np.asarray(static_value(got["/world/cameras/head/image"], "Pinhole:image_from_camera"))
    np.testing.assert_allclose(K.reshape(3, 3).T, head.K)  # stored column-major
    # the camera pose per frame
    tr = by_frame(got["/world/cameras/head"], "Transform3D:translation")
    assert head.T_base_cam is not None
    np.testing.assert_allclose(
        np.array([tr[f] for f in range(F)]).reshape(F, 3), head.T_base_cam[:, :3, 3], atol=1e-6
    )
    # the graph: positions exactly as stored (float32), invalid nodes marked with their reason
    assert ep.graph is not None
    robot = by_frame(got["/world/graph/robot_nodes"], "Points3D:positions")
    objs = by_frame(got["/world/graph/object_nodes"], "Points3D:positions")
    bad = by_frame(got["/world/graph/invalid_nodes"], "Points3D:labels")
    for f, g in enumerate(ep.graph.graphs):
        np.testing.assert_allclose(np.asarray(robot[f]), g.positions[:4], rtol=1e-6, atol=1e-7)
        finite = np.isfinite(g.positions[4:]).all(axis=1)
        np.testing.assert_allclose(
            np.asarray(objs[f]).reshape(-1, 3), g.positions[4:][finite], rtol=1e-6, atol=1e-7
        )
        assert bad.get(f, []) == (["j1 ✗ stale"] if f % 6 == 1 else [])
    # an object node without a position: a red ray from the camera through its box centre
    rays = by_frame(got["/world/graph/invalid_rays"], "LineStrips3D:strips")
    ray_labels = by_frame(got["/world/graph/invalid_rays"], "LineStrips3D:labels")
    assert sorted(f for f, r in rays.items() if r) == [f for f in range(F) if f % 5 == 0]
    for f in range(0, F, 5):
        (ray,) = rays[f]
        assert ray_labels[f] == ["pepper ✗ depth out of range"]
        d = np.linalg.inv(head.K) @ [10.0, 4.0, 1.0]  # box centre; the head's rotation is the identity
        np.testing.assert_allclose(ray[0], head.T_base_cam[f, :3, 3], atol=1e-6)
        np.testing.assert_allclose(ray[1], head.T_base_cam[f, :3, 3] + 2.0 * d / np.linalg.norm(d), atol=1e-5)
    kin = by_frame(got["/world/graph/kinematic_edges"], "LineStrips3D:strips")
    obj_edges = by_frame(got["/world/graph/object_edges"], "LineStrips3D:strips")
    assert all(len(kin[f]) == 3 for f in range(F))
    assert all(
        len(obj_edges[f]) == (1 if f % 5 == 0 else 2) for f in range(F)
    )  # none to a node without position
    labels = by_frame(got["/world/cameras/head/image/detections"], "Boxes2D:labels")
    assert labels[0] == ["fish 0.90", "pepper 0.80 ✗ depth"] and labels[1] == ["fish 0.90", "pepper 0.80"]
    # the imagined future beside the actual positions at t'
    imagined = by_frame(got["/world/future/objects_imagined"], "Points3D:positions")
    actual = by_frame(got["/world/future/objects_actual"], "Points3D:positions")
    np.testing.assert_allclose(np.asarray(imagined[2]), [[0.5, 0.12, 0.01]], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(actual[2]), [ep.graph.graphs[5].positions[4]], rtol=1e-6)
    imagined_q = by_frame(got["/timeseries/joints/waist/imagined"], "Scalars:scalars")
    assert ep.cot is not None
    for rec in ep.cot.records:  # plotted at t'' where it overlays the actual state
        assert imagined_q[rec["future_state_frame"]] == pytest.approx([rec["future_state"]["joints"][0]])
    assert "/timeseries/joints/left_finger/imagined" not in got  # a null joint is not invented
    # time series: the 150 Hz stream on the clock timeline only, flagged alignment frames marked
    s150 = got["/timeseries/joints/waist/state"]
    assert temporal_rows(s150) == F * 5 and all(
        FRAME_TIMELINE not in rb.schema.names for rb in s150 if rb.num_rows > 1
    )
    flagged = by_frame(got["/timeseries/align/left_wrist.rgb/flagged"], "Scalars:scalars")
    assert sorted(flagged) == [f for f in range(F) if f % 4 == 1]
    assert sorted(by_frame(got["/timeseries/align/frame_invalid"], "Scalars:scalars")) == [0, 7, 14, 21]
    # text documents
    assert temporal_rows(got["/text/cot"]) == F
    assert "Alignment report" in static_value(got["/text/alignment_report"], "TextDocument:text")[0]


def test_robot_model_is_posed_from_joint_states(tmp_path: Path) -> None:
    ep = synthetic_episode()
    assert ep.state is not None
    got = save(ep, tmp_path / "robot.rrd")
    assert any(
        p.startswith("/world/wx200/visual_geometries/") for p in got
    )  # the URDF's geometry, under world
    quats = by_frame(got["/world/robot/joints/waist"], "Transform3D:quaternion")
    parents = by_frame(got["/world/robot/joints/waist"], "Transform3D:parent_frame")
    assert sorted(quats) == [f for f in range(ep.num_frames) if f != 3]  # no pose at the invalid frame
    for f, q in quats.items():  # revolute about z, origin rpy 0: (0, 0, sin(q/2), cos(q/2))
        a = ep.state[f, 0]
        np.testing.assert_allclose(np.ravel(q), [0, 0, math.sin(a / 2), math.cos(a / 2)], atol=1e-6)
        assert parents[f] == ["wx200/base_link"]
    import rerun.urdf as rru

    right = rru.UrdfTree.from_file_path(WX200).get_joint_by_name("right_finger")
    assert right is not None and right.mimic is not None and right.mimic.joint == "left_finger"
    mimic = by_frame(got["/world/robot/joints/right_finger"], "Transform3D:translation")
    assert sorted(mimic) == sorted(quats)
    for f, v in mimic.items():  # prismatic: origin + axis * (multiplier * driver + offset)
        value = right.mimic.multiplier * ep.state[f, 5] + right.mimic.offset
        expected = np.asarray(right.origin_xyz) + np.asarray(right.axis) * value
        np.testing.assert_allclose(np.ravel(v), expected, atol=1e-6)
    assert static_value(got["/world"], "Transform3D:parent_frame") == ["wx200/base_link"]


def test_options_are_checked(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import socket

    with pytest.raises(ViewError, match="exactly one of --work"):
        ViewOptions()
    with pytest.raises(ViewError, match="exactly one of --work"):
        ViewOptions(work=tmp_path, shards=tmp_path)
    with pytest.raises(ViewError, match="exclude each other"):
        ViewOptions(work=tmp_path, save=tmp_path / "a.rrd", connect="rerun+http://127.0.0.1:9876/proxy")
    with pytest.raises(ViewError, match=r"\.rrd"):
        ViewOptions(work=tmp_path, save=tmp_path / "a.txt")
    with pytest.raises(ViewError, match="memory-limit"):
        ViewOptions(work=tmp_path, memory_limit="lots")
    assert ViewOptions(work=tmp_path, memory_limit="75%").memory_limit == "75%"
    with pytest.raises(AnnotatorError, match="not a work folder"):
        view_episode(ViewOptions(work=tmp_path, save=tmp_path / "x.rrd"))
    with socket.socket() as s:  # a port nothing listens at: refused at once instead of hanging
        s.bind(("127.0.0.1", 0))
        free = s.getsockname()[1]
    with pytest.raises(ViewError, match="nothing listens"):
        view_episode(ViewOptions(work=tmp_path, connect=f"rerun+http://127.0.0.1:{free}/proxy"))
    with pytest.raises(ViewError, match="not a Rerun URL"):
        view_episode(ViewOptions(work=tmp_path, connect="http://127.0.0.1:9876"))
    # spawning on a machine without a display says what to do instead
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(ViewError, match="--save FILE.rrd"):
        open_recording(synthetic_episode(4), ViewOptions(work=tmp_path))


# ------------------------------------------------------------------------------------ simulated episode


EXPECTED_ENTITIES = [
    "/world",
    "/world/robot/tf_static",
    *[
        f"/world/cameras/{c}{s}"
        for c in ("head", "left_wrist", "right_wrist")
        for s in ("", "/image", "/image/rgb")
    ],
    "/world/cameras/head/image/depth",
    "/world/cameras/head/image/detections",
    "/world/cameras/head/image/future_boxes",
    "/world/graph/robot_nodes",
    "/world/graph/object_nodes",
    "/world/graph/invalid_nodes",
    "/world/graph/kinematic_edges",
    "/world/graph/object_edges",
    "/world/future/objects_imagined",
    "/world/future/objects_actual",
    "/world/future/end_effectors_imagined",
    "/world/future/end_effectors_actual",
    "/world/future/offsets",
    "/text/cot",
    "/text/alignment_report",
    "/timeseries/align/head.rgb/abs_dt_ms",
]


def test_view_work_folder_against_the_stages(staged_work: Any, tmp_path: Path) -> None:
    import pyarrow.parquet as pq
    from typer.testing import CliRunner

    from annotator.cli import app
    from annotator.workdir import Workdir

    work = Workdir(staged_work("cot"))
    (episode,) = work.episodes()
    cfg = work.load_pipeline()
    out = tmp_path / "ep.rrd"
    res = CliRunner().invoke(app, ["view", "--work", str(work.root), "--save", str(out)])
    assert res.exit_code == 0, res.output
    got = read_rrd(out)
    missing = [p for p in EXPECTED_ENTITIES if p not in got]
    assert not missing, missing
    for j in cfg.robot.joints:
        assert f"/timeseries/joints/{j}/state" in got and f"/timeseries/joints/{j}/command" in got
        assert f"/world/robot/joints/{j}" in got

    ep_dir = work.episode_dir(episode)
    frames = pq.read_table(ep_dir / "align" / "frames.parquet")
    graph = pq.read_table(ep_dir / "graph" / "graph.parquet").to_pylist()
    cot = pq.read_table(ep_dir / "cot" / "cot.parquet").to_pylist()
    F = frames.num_rows
    # frames per entity: one image per matched frame and camera, the graph and CoT on every frame
    for cam in cfg.cameras:
        matched = [
            f
            for f, r in zip(
                frames.column("frame_index").to_pylist(),
                frames.column(f"{cam}.rgb.row").to_pylist(),
                strict=True,
            )
            if r is not None
        ]
        assert sorted(by_frame(got[f"/world/cameras/{cam}/image/rgb"], "EncodedImage:blob")) == matched
    depth = by_frame(got["/world/cameras/head/image/depth"], "DepthImage:meter")
    assert len(depth) == sum(r is not None for r in frames.column("head.depth.row").to_pylist())
    assert set(np.ravel(list(depth.values()))) == {1000.0}  # uint16 mm with its metre scale
    fmt = by_frame(got["/world/cameras/head/image/depth"], "DepthImage:format")
    info = json.loads((ep_dir / "ingest" / "camera_info.json").read_text())
    assert all(
        v[0]["width"] == info["head"]["width"] and v[0]["height"] == info["head"]["height"]
        for v in fmt.values()
    )
    K = (
        np.asarray(static_value(got["/world/cameras/head/image"], "Pinhole:image_from_camera"))
        .reshape(3, 3)
        .T
    )
    np.testing.assert_allclose(K, np.asarray(info["head"]["K"]).reshape(3, 3), rtol=1e-6)
    for name in ("robot_nodes", "object_nodes", "kinematic_edges", "text_cot"):
        path = "/text/cot" if name == "text_cot" else f"/world/graph/{name}"
        assert temporal_rows(got[path]) == F == len(graph) == len(cot)
    # the 150 Hz streams: every message, on the clock timeline
    n_state = pq.read_metadata(ep_dir / "ingest" / "streams" / "joint_state.parquet").num_rows
    assert temporal_rows(got[f"/timeseries/joints/{cfg.robot.joints[0]}/state"]) == n_state
    # the 3D nodes are the graph stage's values
    robot = by_frame(got["/world/graph/robot_nodes"], "Points3D:positions")
    objs = by_frame(got["/world/graph/object_nodes"], "Points3D:positions")
    wrist = by_frame(got["/world/cameras/left_wrist"], "Transform3D:translation")
    for row in graph:
        pos = np.asarray(row["node_positions"], dtype=np.float64)
        types = np.asarray(row["node_types"])
        is_robot = np.isin(types, ("joint", "end_effector"))
        finite = np.isfinite(pos).all(axis=1)
        f = row["frame_index"]
        np.testing.assert_allclose(
            np.asarray(robot[f]).reshape(-1, 3), pos[is_robot & finite], rtol=1e-6, atol=1e-6
        )
        np.testing.assert_allclose(
            np.asarray(objs[f]).reshape(-1, 3), pos[~is_robot & finite], rtol=1e-6, atol=1e-6
        )
        T = next(
            np.asarray(p["T_base_cam"]).reshape(4, 4)
            for p in row["camera_poses"]
            if p["camera"] == "left_wrist"
        )
        np.testing.assert_allclose(
            np.ravel(wrist[f]), T[:3, 3], atol=1e-6
        )  # the wrist camera moves with the arm
    # the CoT's imagined future is the record's, drawn at t beside the graph at t'
    imagined = by_frame(got["/world/future/objects_imagined"], "Points3D:positions")
    for row in cot[::17]:
        rec = json.loads(row["json"])
        want = [o["position"] for o in rec["future_objects"] if o["position"] is not None]
        np.testing.assert_allclose(
            np.asarray(imagined.get(row["frame_index"], [])).reshape(-1, 3),
            np.asarray(want).reshape(-1, 3),
            rtol=1e-6,
            atol=1e-6,
        )
    # the simulator's truth, at the frames align matched it to
    truth = by_frame(got["/world/truth/objects"], "Boxes3D:centers")
    true_pos = (
        pq.read_table(ep_dir / "ingest" / "streams" / "truth_object_poses.parquet")
        .column("position")
        .to_pylist()
    )
    matched_truth = [
        (f, r)
        for f, r in zip(
            frames.column("frame_index").to_pylist(),
            frames.column("truth_object_poses.row").to_pylist(),
            strict=True,
        )
        if r is not None
    ]
    assert sorted(truth) == [f for f, _ in matched_truth]
    for f, r in matched_truth[::13]:
        np.testing.assert_allclose(np.asarray(truth[f]).reshape(-1, 3), true_pos[r], atol=1e-6)
    report = static_value(got["/text/alignment_report"], "TextDocument:text")[0]
    assert json.loads((ep_dir / "align" / "report.json").read_text())["episode"] in report


def test_view_shards(staged_work: Any, tmp_path: Path) -> None:
    import pyarrow.parquet as pq

    from annotator.shards.builder import build_shards
    from annotator.workdir import Workdir

    work = Workdir(staged_work("cot"))
    cfg = work.load_pipeline()
    shards = tmp_path / "shards"
    build_shards(work, cfg, work.episodes(), shards)
    out = view_episode(ViewOptions(shards=shards, episode="0", save=tmp_path / "s.rrd"))
    assert out == tmp_path / "s.rrd"
    got = read_rrd(out)
    rows = pq.read_table(shards / "data" / "shard-00000.parquet").to_pylist()
    robot = by_frame(got["/world/graph/robot_nodes"], "Points3D:positions")
    objs = by_frame(got["/world/graph/object_nodes"], "Points3D:positions")
    head = by_frame(got["/world/cameras/head/image/rgb"], "EncodedImage:blob")
    depth = by_frame(got["/world/cameras/head/image/depth"], "DepthImage:meter")
    assert sorted(robot) == [r["frame_index"] for r in rows] == sorted(depth)
    for r in rows[::11]:
        pos = np.asarray(r["graph.node_positions"])
        is_robot = np.isin(r["graph.node_types"], ("joint", "end_effector"))
        np.testing.assert_allclose(
            np.asarray(robot[r["frame_index"]]).reshape(-1, 3), pos[is_robot], rtol=1e-6
        )
        np.testing.assert_allclose(
            np.asarray(objs[r["frame_index"]]).reshape(-1, 3), pos[~is_robot], rtol=1e-6
        )
        assert bytes(head[r["frame_index"]][0]) == r["observation.images.head"]
    with pytest.raises(AnnotatorError, match="no episode '7'"):
        view_episode(ViewOptions(shards=shards, episode="7", save=tmp_path / "t.rrd"))


def test_view_before_graph_poses_cameras_by_kinematics(staged_work: Any, tmp_path: Path) -> None:
    """With ingest and align only: images, time series, and the cameras posed by FK of the URDF;
    then with ingest alone."""
    from annotator.workdir import Workdir

    work = Workdir(staged_work("align"))
    tmp_work = tmp_path / "work"
    shutil.copytree(work.root, tmp_work)
    for stage in ("graph", "cot"):
        shutil.rmtree(Workdir(tmp_work).stage_dir(work.episodes()[0], stage), ignore_errors=True)
    got = read_rrd(view_episode(ViewOptions(work=tmp_work, save=tmp_path / "a.rrd")))  # type: ignore[arg-type]
    assert "/world/graph/robot_nodes" not in got and "/text/cot" not in got
    assert temporal_rows(got["/world/cameras/left_wrist"]) > 0
    head = by_frame(got["/world/cameras/head"], "Transform3D:translation")
    assert len({tuple(np.round(np.ravel(v), 6)) for v in head.values()}) == 1  # fixed on the torso
    # the wrist camera moves, posed by FK exactly where the graph stage poses it
    import pyarrow.parquet as pq

    graph_rows = pq.read_table(work.stage_dir(work.episodes()[0], "graph") / "graph.parquet",
                               columns=["frame_index", "camera_poses"]).to_pylist()
    truth = {r["frame_index"]: next(np.asarray(c["T_base_cam"]).reshape(4, 4)[:3, 3]
                                    for c in r["camera_poses"] if c["camera"] == "left_wrist") for r in graph_rows}
    wrist = by_frame(got["/world/cameras/left_wrist"], "Transform3D:translation")
    assert len(wrist) > 10 and len({tuple(np.round(np.ravel(v), 4)) for v in wrist.values()}) > 1
    for f, v in wrist.items():
        np.testing.assert_allclose(np.ravel(v), truth[f], atol=1e-5)
    # ingest alone: the reference camera's images define the frames, the 150 Hz streams are all there
    episode = work.episodes()[0]
    shutil.rmtree(Workdir(tmp_work).stage_dir(episode, "align"))
    got = read_rrd(view_episode(ViewOptions(work=tmp_work, save=tmp_path / "i.rrd")))  # type: ignore[arg-type]
    streams = Workdir(tmp_work).stage_dir(episode, "ingest") / "streams"
    n_head = pq.read_metadata(streams / "head.rgb.parquet").num_rows
    assert temporal_rows(got["/world/cameras/head/image/rgb"]) == n_head
    assert temporal_rows(got["/world/cameras/left_wrist/image/rgb"]) == n_head  # nearest image per frame
    assert not any(p.startswith("/timeseries/align") for p in got)
    n_state = pq.read_metadata(streams / "joint_state.parquet").num_rows
    assert temporal_rows(got["/timeseries/joints/left_joint1/state"]) == n_state


def test_connect_streams_to_a_running_viewer(tmp_path: Path) -> None:
    """--connect: a headless Rerun server (`rerun --save`, the viewer's gRPC endpoint) receives everything."""
    import signal
    import socket
    import subprocess
    import sys
    import time
    import warnings

    from annotator.view import _listening

    rerun = Path(sys.executable).with_name("rerun")
    if not rerun.is_file():
        pytest.skip("the rerun executable is not installed next to python")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "received.rrd"
    server = subprocess.Popen(
        [str(rerun), "--port", str(port), "--bind", "127.0.0.1", "--save", str(out)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 20
        while not _listening(port) and time.monotonic() < deadline:
            time.sleep(0.1)
        ep = synthetic_episode(8)
        rec = open_recording(ep, ViewOptions(work=tmp_path, connect=f"rerun+http://127.0.0.1:{port}/proxy"))
        record_episode(rec, ep)
        rec.flush()
        rec.disconnect()
    finally:
        server.send_signal(signal.SIGINT)
        server.wait(20)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a streamed .rrd has no footer
        got = read_rrd(out)
    assert temporal_rows(got["/world/graph/robot_nodes"]) == 8
    assert temporal_rows(got["/world/cameras/head/image/rgb"]) == len(ep.cameras[0].image_frames)


def test_work_folder_depth_follows_depth_scale_and_rejects_8bit_png(tmp_path: Path) -> None:
    """The viewer decodes depth with the graph stage's decoder: ``depth_scale`` sets the units of
    16UC1 and 16-bit PNG alike, and an 8-bit PNG is an error, never metres (issue #12)."""
    import cv2
    import pyarrow.parquet as pq

    from annotator import schemas
    from annotator.perception.images import decode_depth
    from annotator.view.workfolder import depth_images

    units = np.arange(12 * 16, dtype=np.uint16).reshape(12, 16) * 37  # 0.1 mm units
    ok16, png16 = cv2.imencode(".png", units)
    ok8, png8 = cv2.imencode(".png", (units % 256).astype(np.uint8))
    assert ok16 and ok8
    payloads = [("16UC1", units.tobytes(), 32), ("png", png16.tobytes(), 0), ("png", png8.tobytes(), 0)]
    rows = [{"stamp_ns": i, "log_time_ns": i, "frame_id": "cam", "encoding": enc, "width": 16, "height": 12,
             "step": step, "log_seq": 0, "size": len(data), "data": data}
            for i, (enc, data, step) in enumerate(payloads)]
    path = tmp_path / "cam.depth.parquet"
    pq.write_table(pa.Table.from_pylist(rows, schema=schemas.schema("ingest_image")), path)

    scale = 0.0001
    (raw, png), meter = depth_images(path, np.array([0, 1]), scale)
    assert meter == pytest.approx(1 / scale)
    for arr, row in ((raw, rows[0]), (png, rows[1])):
        np.testing.assert_array_equal(arr, units)
        np.testing.assert_allclose(arr / meter, decode_depth(row, scale), rtol=1e-6)
    with pytest.raises(AnnotatorError, match="8 bits"):
        depth_images(path, np.array([2]), scale)
