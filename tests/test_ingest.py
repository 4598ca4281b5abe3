"""The ingest stage on small logs written with our writers in all three formats."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
from _synthetic import stub_urdf

from annotator import rosmsg
from annotator.config import load_pipeline
from annotator.episode_plan import episode_id
from annotator.errors import GeometryError, LogError, TopicError
from annotator.geometry import quat_xyzw_to_matrix
from annotator.ingest_streams import compressed_encoding, jpeg_size, png_size
from annotator.sim.writers import open_log_writer
from annotator.sources.payloads import LogPayloads, StreamIndex
from annotator.stages.ingest import ingest_logs
from annotator.workdir import Workdir

ROOT = Path(__file__).resolve().parent.parent
FORMATS = ("mcap", "rosbag2", "rosbag1")
SUFFIX = {"mcap": ".mcap", "rosbag2": "", "rosbag1": ".bag"}
JOINTS = ["b_joint", "a_joint", "c_joint"]
W, H = 32, 24

PIPELINE = """
name = "tiny"
[robot]
urdf = "{urdf}"
base_frame = "base_link"
joints = ["a_joint", "b_joint", "c_joint"]
end_effectors = ["left_tcp", "right_tcp"]

[cameras.head]
rgb = "/head/color/image_raw/compressed"
depth = "/head/depth/image_raw"
info = "/head/color/camera_info"
frame = "head_camera_optical_frame"
truth = "/sim/head/truth"

[cameras.wrist]
rgb = "wrist/image_raw"
frame = "wrist_optical"
intrinsics = [20.0, 21.0, 16.0, 12.0]

[streams]
joint_state = "/joint_states"
joint_command = "/joint_commands"
truth_object_poses = "/sim/truth/object_poses"
{extra}
"""


def write_pipeline(tmp: Path, extra: str = "", **replace: str) -> Path:
    urdf = tmp / "tiny.urdf"  # names what the pipeline names (checked when the pipeline is loaded)
    urdf.write_text(stub_urdf(JOINTS, links=("head_camera_optical_frame", "wrist_optical")))
    text = PIPELINE.format(urdf=urdf, extra=extra)
    for old, new in replace.items():
        text = text.replace(old, new)
    path = tmp / "tiny.toml"
    path.write_text(text)
    return path


@dataclass
class Truth:
    jpegs: list[bytes] = field(default_factory=list)
    rgb_stamps: list[int] = field(default_factory=list)
    rgb_log: list[int] = field(default_factory=list)
    depth: list[np.ndarray] = field(default_factory=list)
    wrist: list[np.ndarray] = field(default_factory=list)
    joint_pos: list[list[float]] = field(default_factory=list)
    joint_stamps: list[int] = field(default_factory=list)
    T: np.ndarray = field(default_factory=lambda: np.eye(4))
    meta: dict[str, object] = field(default_factory=dict)


def write_log(
    path: Path, fmt: str, frames: int = 12, joints: int = 60, skip: set[str] | None = None
) -> Truth:
    """A tiny bimanual-style log: JPEG + 16UC1 depth + CameraInfo, a raw rgb8 camera, joints, tf, metadata."""
    skip = skip or set()
    rng = np.random.default_rng(7)
    truth = Truth()
    truth.T[:3, 3] = [0.1, -0.05, 1.2]
    truth.T[:3, :3] = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], dtype=float)
    truth.meta = {"task": "food_preparation", "seed": 3, "objects": [{"label": "fish"}]}
    t0 = 1_700_000_000_000_000_000
    K = np.array([[30.0, 0, 16], [0, 30.0, 12], [0, 0, 1]])
    events: list[tuple[int, str, str, object]] = []
    events.append(
        (
            t0,
            "/tf_static",
            "tf2_msgs/msg/TFMessage",
            rosmsg.tf_message([("base_link", "head_camera_optical_frame", truth.T, t0)]),
        )
    )
    events.append((t0, "/episode_metadata", "std_msgs/msg/String", rosmsg.string(json.dumps(truth.meta))))
    for i in range(frames):
        stamp = t0 + 10_000_000 + i * 33_333_333
        lt = stamp + int(rng.integers(1_000_000, 9_000_000))
        img = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
        ok, buf = cv2.imencode(".jpg", img)
        assert ok
        truth.jpegs.append(bytes(buf))
        truth.rgb_stamps.append(stamp)
        truth.rgb_log.append(lt)
        depth = rng.integers(300, 3000, (H, W), dtype=np.uint16)
        truth.depth.append(depth)
        wrist = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
        truth.wrist.append(wrist)
        events.append(
            (
                lt,
                "/head/color/image_raw/compressed",
                "sensor_msgs/msg/CompressedImage",
                rosmsg.compressed_image(stamp, "head_camera_optical_frame", "jpeg", truth.jpegs[-1]),
            )
        )
        events.append(
            (
                lt + 1,
                "/head/depth/image_raw",
                "sensor_msgs/msg/Image",
                rosmsg.image(stamp, "head_camera_optical_frame", "16UC1", depth),
            )
        )
        events.append(
            (
                lt + 2,
                "/head/color/camera_info",
                "sensor_msgs/msg/CameraInfo",
                rosmsg.camera_info(stamp, "head_camera_optical_frame", W, H, K),
            )
        )
        events.append(
            (
                lt + 3,
                "/wrist/image_raw",
                "sensor_msgs/msg/Image",
                rosmsg.image(stamp + 5, "wrist_optical", "rgb8", wrist),
            )
        )
        events.append(
            (
                lt + 4,
                "/sim/head/truth",
                "sensor_msgs/msg/JointState",
                rosmsg.joint_state(
                    stamp - 100, ["a_joint", "b_joint", "c_joint"], [i, 2 * i, 3 * i], frame_id=str(i)
                ),
            )
        )
        events.append(
            (
                lt + 5,
                "/sim/truth/object_poses",
                "geometry_msgs/msg/PoseArray",
                rosmsg.pose_array(
                    stamp - 100,
                    "base_link",
                    [[0.5, 0.1 * i, 0.8], [0.4, 0.0, 0.8]],
                    [[0, 0, 0, 1], [0, 0, np.sin(0.2), np.cos(0.2)]],
                ),
            )
        )
    for i in range(joints):
        stamp = t0 + i * 6_666_667
        pos = [float(np.sin(i / 9)), float(i), -float(i) / 2]
        truth.joint_pos.append(pos)
        truth.joint_stamps.append(stamp)
        events.append(
            (
                stamp + 300_000,
                "/joint_states",
                "sensor_msgs/msg/JointState",
                rosmsg.joint_state(stamp, JOINTS, pos, velocity=[0.0, 1.0, 2.0]),
            )
        )
        events.append(
            (
                stamp + 200_000,
                "/joint_commands",
                "sensor_msgs/msg/JointState",
                rosmsg.joint_state(stamp, JOINTS, [p + 0.01 for p in pos]),
            )
        )
    events.sort(key=lambda e: e[0])
    with open_log_writer(path, fmt) as log:  # type: ignore[arg-type]
        for lt, topic, msgtype, msg in events:
            if topic not in skip:
                log.write(topic, msgtype, lt, msg)
        log.set_metadata("episode", {"json": json.dumps(truth.meta)})
    return truth


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Path], Truth]:
    root = tmp_path_factory.mktemp("ingest_logs")
    out: dict[str, Path] = {}
    truth = Truth()
    for fmt in FORMATS:
        out[fmt] = root / fmt / f"episode_7{SUFFIX[fmt]}"
        out[fmt].parent.mkdir()
        truth = write_log(out[fmt], fmt)
    return out, truth


@pytest.fixture(scope="module")
def ingested(
    logs: tuple[dict[str, Path], Truth], tmp_path_factory: pytest.TempPathFactory
) -> dict[str, Path]:
    paths, _truth = logs
    root = tmp_path_factory.mktemp("ingest_work")
    cfg = load_pipeline(write_pipeline(root))
    out = {}
    for fmt, log in paths.items():
        work = Workdir(root / f"work_{fmt}")
        res = list(ingest_logs([log], cfg, work))
        assert [ep for ep, _ in res] == ["episode_7"]
        out[fmt] = work.stage_dir("episode_7", "ingest")
    return out


def test_streams_match_the_ground_truth(
    ingested: dict[str, Path], logs: tuple[dict[str, Path], Truth]
) -> None:
    _paths, truth = logs
    ing = ingested["mcap"]
    names = sorted(p.name for p in (ing / "streams").iterdir())
    assert names == [
        "head.depth.parquet",
        "head.rgb.parquet",
        "head.truth.parquet",
        "joint_command.parquet",
        "joint_state.parquet",
        "truth_object_poses.parquet",
        "wrist.rgb.parquet",
    ]
    rgb = pq.read_table(ing / "streams" / "head.rgb.parquet")
    assert rgb.schema.metadata[b"graphcot.schema_name"] == b"ingest_image"
    # an index of the log (not the [graph] camera's depth or segmentation): the bytes exactly as logged,
    # read back from the log by their position
    assert rgb.column("data").null_count == rgb.num_rows
    assert rgb.column("size").to_pylist() == [len(j) for j in truth.jpegs]
    assert rgb.column("log_seq").to_pylist() == [0] * rgb.num_rows
    index = StreamIndex.read(ing / "streams" / "head.rgb.parquet", "head.rgb", "/head/color/image_raw/compressed")
    with LogPayloads(_paths["mcap"], [index]) as lp:
        assert [lp.get("head.rgb", r).tobytes() for r in range(rgb.num_rows)] == truth.jpegs
    assert rgb.column("stamp_ns").to_pylist() == truth.rgb_stamps
    assert rgb.column("log_time_ns").to_pylist() == truth.rgb_log
    assert set(rgb.column("encoding").to_pylist()) == {"jpeg"}
    assert set(rgb.column("width").to_pylist()) == {W} and set(rgb.column("height").to_pylist()) == {H}
    depth = pq.read_table(ing / "streams" / "head.depth.parquet")
    assert set(depth.column("encoding").to_pylist()) == {"16UC1"} and set(
        depth.column("step").to_pylist()
    ) == {2 * W}
    for raw, want in zip(depth.column("data").to_pylist(), truth.depth, strict=True):
        np.testing.assert_array_equal(np.frombuffer(raw, "<u2").reshape(H, W), want)
    wrist = pq.read_table(ing / "streams" / "wrist.rgb.parquet")
    assert wrist.column("encoding").to_pylist()[0] == "rgb8"
    with LogPayloads(_paths["mcap"], [StreamIndex.read(ing / "streams" / "wrist.rgb.parquet", "wrist.rgb",
                                                       "/wrist/image_raw")]) as lp:
        np.testing.assert_array_equal(lp.get("wrist.rgb", 3).reshape(H, W, 3), truth.wrist[3])
    js = pq.read_table(ing / "streams" / "joint_state.parquet")
    assert js.num_rows == 60 and js.schema.metadata[b"graphcot.schema_name"] == b"ingest_joints"
    assert js.column("name")[0].as_py() == JOINTS  # the log's order, not the config's
    np.testing.assert_array_equal(np.array(js.column("position").to_pylist()), truth.joint_pos)
    assert js.column("stamp_ns").to_pylist() == truth.joint_stamps
    assert js.column("velocity")[5].as_py() == [0.0, 1.0, 2.0] and js.column("effort")[5].as_py() == []
    cmd = pq.read_table(ing / "streams" / "joint_command.parquet")
    np.testing.assert_allclose(np.array(cmd.column("position").to_pylist()), np.array(truth.joint_pos) + 0.01)
    tr = pq.read_table(ing / "streams" / "head.truth.parquet")
    assert tr.column("frame_id").to_pylist() == [str(i) for i in range(12)]
    poses = pq.read_table(ing / "streams" / "truth_object_poses.parquet")
    assert poses.column("position")[4].as_py() == [[0.5, 0.1 * 4, 0.8], [0.4, 0.0, 0.8]]
    np.testing.assert_allclose(
        poses.column("orientation_xyzw")[4].as_py()[1], [0, 0, np.sin(0.2), np.cos(0.2)]
    )


def test_side_files(ingested: dict[str, Path], logs: tuple[dict[str, Path], Truth]) -> None:
    _paths, truth = logs
    for fmt, ing in ingested.items():
        info = json.loads((ing / "camera_info.json").read_text())
        assert info["head"]["K"] == [30.0, 0, 16, 0, 30.0, 12, 0, 0, 1]
        assert (
            info["head"]["source"] == "/head/color/camera_info"
            and info["head"]["frame_id"] == "head_camera_optical_frame"
        )
        assert info["wrist"] == {
            "width": W,
            "height": H,
            "K": [20.0, 0.0, 16.0, 0.0, 21.0, 12.0, 0.0, 0.0, 1.0],
            "D": [0.0] * 5,
            "distortion_model": "plumb_bob",
            "frame_id": "wrist_optical",
            "source": "config",
        }
        (tf,) = json.loads((ing / "tf_static.json").read_text())
        assert (tf["parent"], tf["child"]) == ("base_link", "head_camera_optical_frame")
        np.testing.assert_allclose(tf["translation"], truth.T[:3, 3])
        np.testing.assert_allclose(
            quat_xyzw_to_matrix(tf["rotation_xyzw"]), truth.T[:3, :3], atol=1e-12
        )
        meta = json.loads((ing / "metadata.json").read_text())
        assert meta["episode"] == "episode_7" and meta["format"] == fmt
        assert meta["sim"] == truth.meta
        assert meta["topics"]["/joint_states"] == {"type": "sensor_msgs/msg/JointState", "count": 60}
        done = json.loads((ing / "DONE.json").read_text())
        assert done["stats"]["messages"]["head.rgb"] == 12 and done["stats"]["messages"]["joint_state"] == 60
        assert done["stats"]["format"] == fmt


def test_all_formats_give_identical_tables(ingested: dict[str, Path]) -> None:
    ref = ingested["mcap"] / "streams"
    for fmt in ("rosbag2", "rosbag1"):
        for p in sorted(ref.iterdir()):
            a, b = pq.read_table(p), pq.read_table(ingested[fmt] / "streams" / p.name)
            assert a.equals(b, check_metadata=True), (fmt, p.name)
        for side in ("camera_info.json", "tf_static.json"):
            assert (ingested[fmt] / side).read_bytes() == (ingested["mcap"] / side).read_bytes()


def test_rerun_skips_and_fresh_run_is_byte_identical(
    logs: tuple[dict[str, Path], Truth], ingested: dict[str, Path], tmp_path: Path
) -> None:
    paths, _ = logs
    cfg = load_pipeline(write_pipeline(tmp_path))
    work = Workdir(tmp_path / "w")
    ((ep, st),) = ingest_logs([paths["mcap"]], cfg, work)
    assert not st["skipped"]
    first = {
        p.relative_to(work.root): p.read_bytes()
        for p in work.stage_dir(ep, "ingest").rglob("*")
        if p.is_file()
    }
    ((ep, st),) = ingest_logs([paths["mcap"]], cfg, work)
    assert st["skipped"]
    again = {
        p.relative_to(work.root): p.read_bytes()
        for p in work.stage_dir(ep, "ingest").rglob("*")
        if p.is_file()
    }
    assert again == first
    work2 = Workdir(tmp_path / "w2")
    list(ingest_logs([paths["mcap"]], cfg, work2))
    for rel, data in first.items():
        assert (work2.root / rel).read_bytes() == data, rel
    # a config change in [streams] makes it stale: re-ingested
    cfg2 = load_pipeline(write_pipeline(tmp_path, extra='clock = "log"'))
    ((ep, st),) = ingest_logs([paths["mcap"]], cfg2, Workdir(tmp_path / "w"))
    assert not st["skipped"]


def test_row_groups_bound_memory(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import annotator.ingest_streams as streams_mod

    monkeypatch.setattr(streams_mod, "ROW_BATCH", 16)
    monkeypatch.setattr(streams_mod, "IMAGE_BATCH", 5)
    log = tmp_path / "ep.mcap"
    write_log(log, "mcap")
    cfg = load_pipeline(write_pipeline(tmp_path))
    work = Workdir(tmp_path / "w")
    list(ingest_logs([log], cfg, work))
    streams = work.stage_dir("ep", "ingest") / "streams"
    assert pq.ParquetFile(streams / "joint_state.parquet").metadata.num_row_groups == 4  # 60 rows / 16
    assert pq.ParquetFile(streams / "head.rgb.parquet").metadata.num_row_groups == 3  # 12 rows / 5


@pytest.mark.parametrize("fmt", FORMATS)
def test_missing_topic_is_a_topic_error(tmp_path: Path, fmt: str) -> None:
    log = tmp_path / f"ep{SUFFIX[fmt]}"
    write_log(log, fmt, frames=3, joints=5, skip={"/joint_commands"})
    cfg = load_pipeline(write_pipeline(tmp_path))
    with pytest.raises(
        TopicError, match=r"ep.*topic /joint_commands \(\[streams\] joint_command\) is not in the log"
    ):
        list(ingest_logs([log], cfg, Workdir(tmp_path / "w")))
    assert not (tmp_path / "w" / "episodes" / "ep" / "ingest").exists()


def test_wrong_type_and_similar_names(tmp_path: Path) -> None:
    log = tmp_path / "ep.mcap"
    write_log(log, "mcap", frames=3, joints=5)
    cfg = load_pipeline(
        write_pipeline(
            tmp_path, **{'joint_command = "/joint_commands"': 'joint_command = "/sim/truth/object_poses"'}
        )
    )
    with pytest.raises(
        TopicError, match="carries geometry_msgs/msg/PoseArray, expected sensor_msgs/msg/JointState"
    ):
        list(ingest_logs([log], cfg, Workdir(tmp_path / "w")))
    cfg = load_pipeline(
        write_pipeline(tmp_path, **{'joint_state = "/joint_states"': 'joint_state = "/joint_state"'})
    )
    with pytest.raises(TopicError, match=r"/joint_state .*similar sensor_msgs/msg/JointState topics: /joint_states"):
        list(ingest_logs([log], cfg, Workdir(tmp_path / "w")))


def test_empty_topic_is_a_topic_error(tmp_path: Path) -> None:
    from rosbags.rosbag1 import Writer

    log = tmp_path / "ep.bag"
    write_log(tmp_path / "full.bag", "rosbag1", frames=3, joints=5)
    # copy every topic but leave /joint_commands registered with no messages
    from annotator.sources import open_log

    store = rosmsg.ros1_typestore()
    with open_log(tmp_path / "full.bag") as src, Writer(log) as w:
        conns = {t: w.add_connection(t, i.msgtype, typestore=store) for t, i in src.topics().items()}
        for m in src.messages():
            if m.topic != "/joint_commands":
                w.write(conns[m.topic], m.log_time_ns, bytes(store.serialize_ros1(m.msg, m.msgtype)))
    cfg = load_pipeline(write_pipeline(tmp_path))
    with pytest.raises(TopicError, match=r"topic /joint_commands .* has no messages"):
        list(ingest_logs([log], cfg, Workdir(tmp_path / "w")))


def test_missing_camera_info_is_a_geometry_error(tmp_path: Path) -> None:
    log = tmp_path / "ep.mcap"
    write_log(log, "mcap", frames=3, joints=5, skip={"/head/color/camera_info"})
    cfg = load_pipeline(write_pipeline(tmp_path))
    with pytest.raises(
        GeometryError, match=r"camera 'head' has no CameraInfo .*intrinsics = \[fx, fy, cx, cy\]"
    ):
        list(ingest_logs([log], cfg, Workdir(tmp_path / "w")))
    # with intrinsics in the config it is fine
    cfg = load_pipeline(
        write_pipeline(
            tmp_path,
            **{
                'truth = "/sim/head/truth"': 'truth = "/sim/head/truth"\nintrinsics = [30.0, 30.0, 16.0, 12.0]'
            },
        )
    )
    list(ingest_logs([log], cfg, Workdir(tmp_path / "w2")))
    info = json.loads((tmp_path / "w2" / "episodes" / "ep" / "ingest" / "camera_info.json").read_text())
    assert info["head"]["source"] == "config" and info["head"]["width"] == W


def test_bad_logs_and_duplicate_ids(tmp_path: Path) -> None:
    cfg = load_pipeline(write_pipeline(tmp_path))
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(LogError, match="empty file"):
        list(ingest_logs([empty], cfg, Workdir(tmp_path / "w")))
    a, b = tmp_path / "a" / "ep.mcap", tmp_path / "b" / "ep.bag"
    a.parent.mkdir()
    b.parent.mkdir()
    write_log(a, "mcap", frames=2, joints=3)
    write_log(b, "rosbag1", frames=2, joints=3)
    with pytest.raises(LogError, match="episode id 'ep' is also the id of"):
        list(ingest_logs([a, b], cfg, Workdir(tmp_path / "w")))


def test_image_header_sizes_match_decoding() -> None:
    rng = np.random.default_rng(0)
    for w, h in ((33, 17), (640, 480), (1, 1)):
        img = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
        for ext, fn in ((".jpg", jpeg_size), (".png", png_size)):
            ok, buf = cv2.imencode(ext, img, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1] if ext == ".jpg" else [])
            assert ok
            data = bytes(buf)
            assert fn(data) == (w, h)
            assert cv2.imdecode(buf, cv2.IMREAD_UNCHANGED).shape[:2] == (h, w)
        ok, buf = cv2.imencode(".png", img[..., 0].astype(np.uint16) * 100)
        assert compressed_encoding("16UC1; compressedDepth", b"\0" * 12 + bytes(buf)) == (
            "compresseddepth",
            w,
            h,
        )
    assert jpeg_size(b"\x89PNG...") is None and compressed_encoding("jpeg", b"garbage!") is None


def test_episode_id() -> None:
    assert episode_id(Path("/x/episode_003.mcap")) == "episode_003"
    assert episode_id(Path("/x/bag_folder/")) == "bag_folder"


def test_simulated_episode_against_its_ground_truth(staged_work) -> None:  # type: ignore[no-untyped-def]
    """The simulator's own record (metadata: renders, dropped frames, fovy) is what ingest finds in its log."""
    work = Workdir(staged_work("ingest"))
    (ep,) = work.episodes()
    ing = work.stage_dir(ep, "ingest")
    meta = json.loads((ing / "metadata.json").read_text())
    sim = meta["sim"]
    assert meta["format"] == "mcap" and sim["task"] == "food_preparation"
    assert meta["log_metadata"]["episode"]["json"] == json.dumps(sim, sort_keys=True)
    width, height = sim["resolution"]
    info = json.loads((ing / "camera_info.json").read_text())
    for cam, renders in sim["renders"].items():
        dropped = set(sim["dropped_frames"][cam])
        kinds = ("rgb", "depth", "segmentation") if cam == "head" else ("rgb", "depth")  # as configured
        assert (ing / "streams" / f"{cam}.segmentation.parquet").is_file() == (cam == "head")
        for kind in kinds:
            t = pq.read_table(
                ing / "streams" / f"{cam}.{kind}.parquet", columns=["width", "height", "encoding"]
            )
            assert t.num_rows == renders - len(dropped), (cam, kind)
            assert set(t.column("width").to_pylist()) == {width} and set(t.column("height").to_pylist()) == {
                height
            }
        truth = pq.read_table(ing / "streams" / f"{cam}.truth.parquet")
        assert truth.column("frame_id").to_pylist() == [str(i) for i in range(renders)]
        f = 0.5 * height / np.tan(np.radians(sim["cameras"][cam]["fovy_deg"]) / 2)
        K = np.array(info[cam]["K"]).reshape(3, 3)
        np.testing.assert_allclose([K[0, 0], K[1, 1]], [f, f], rtol=1e-6)
        assert info[cam]["frame_id"] == sim["cameras"][cam]["frame"]
    tf = json.loads((ing / "tf_static.json").read_text())
    assert {(t["parent"], t["child"]) for t in tf} == {
        ("base_link", "head_camera_optical_frame"),
        ("left_hand", "left_wrist_camera_optical_frame"),
        ("right_hand", "right_wrist_camera_optical_frame"),
    }
    js = pq.read_table(ing / "streams" / "joint_state.parquet")
    assert js.num_rows == int(round(sim["seconds"] * sim["control_hz"])) + 1
    assert set(sim["joint_names"]) <= set(js.column("name")[0].as_py())
