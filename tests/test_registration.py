"""Depth registered to colour (#14): depth with intrinsics and a frame of its own ([cameras.<name>]
depth_info, depth_frame) is back-projected with its own K, moved into the colour frame and matched to the
detections in the colour image.

Two checks of the geometry: an analytic scene ray-cast by both cameras (a RealSense-like pair: depth fx
half the colour's, another size, 25 mm baseline and a small rotation), and a simulated log whose head depth
is rewritten as such a camera (every second colour pixel, with a K and a tf_static frame of its own),
whose object nodes must match the simulator's truth as well as the original depth's do."""

from __future__ import annotations

import dataclasses
import json
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from annotator.geometry import make_transform, rpy_to_matrix
from annotator.perception.registration import register_depth

K_C = np.array([[300.0, 0.0, 159.5], [0.0, 300.0, 119.5], [0.0, 0.0, 1.0]])  # colour, 320x240
K_D = np.array([[160.0, 0.0, 101.0], [0.0, 160.0, 76.0], [0.0, 0.0, 1.0]])  # depth, 200x150, wider view


def _raycast(K: np.ndarray, size: tuple[int, int], T_c_cam: np.ndarray) -> np.ndarray:
    """Depth (metres along the camera's axis) of a scene given in the colour frame: a tilted plane and a
    sphere in front of it, seen by a camera at ``T_c_cam`` (colour <- camera)."""
    w, h = size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
    d = rays @ T_c_cam[:3, :3].T  # directions in the colour frame (camera z = 1)
    o = T_c_cam[:3, 3]
    n, off = np.array([0.0, -0.4, -1.0]), -1.0  # plane n . p = off
    t = (off - n @ o) / (d @ n)
    c, r = np.array([0.04, 0.03, 0.7]), 0.08
    oc = o - c
    a = np.einsum("...i,...i", d, d)
    b = 2 * np.einsum("...i,i", d, oc)
    disc = b * b - 4 * a * (oc @ oc - r * r)
    with np.errstate(invalid="ignore"):
        ts = (-b - np.sqrt(disc)) / (2 * a)
    t = np.where((disc > 0) & (ts > 0) & (ts < t), ts, t)
    return t.astype(np.float32)  # the ray's camera-frame z is 1: t is the depth


def test_register_depth_matches_the_colour_cameras_own_depth() -> None:
    T_c_d = make_transform(rpy_to_matrix((0.0, 0.03, -0.02)), [0.025, 0.002, -0.001])
    depth_d = _raycast(K_D, (200, 150), T_c_d)
    truth = _raycast(K_C, (320, 240), np.eye(4))
    reg = register_depth(depth_d, K_D, K_C, T_c_d, (320, 240))
    assert reg.shape == (240, 320) and reg.dtype == np.float32
    both = (reg > 0) & (truth > 0)
    assert both.mean() > 0.97  # a coarser depth image leaves no holes inside surfaces
    err = np.abs(reg[both] - truth[both])
    # Off the sphere's outline (where one depth pixel spans both surfaces) the depth is exact to < 1 mm.
    assert np.median(err) < 1e-3 and np.percentile(err, 90) < 3e-3
    # Without the frame (the baseline and rotation ignored) it is not.
    naive = register_depth(depth_d, K_D, K_C, np.eye(4), (320, 240))
    ok = (naive > 0) & (truth > 0)
    assert np.median(np.abs(naive[ok] - truth[ok])) > 3 * np.median(err)


def _rewrite_depth(src: Path, dst: Path, R_c_d: np.ndarray) -> np.ndarray:
    """``src`` with the head depth replaced by a camera of its own: every second colour pixel's ray (odd
    columns and rows), rotated by ``R_c_d`` about the optical centre, with its CameraInfo on
    /head/depth/camera_info and frame head_depth_optical_frame on /tf_static. Returns its K."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    from annotator import rosmsg

    K_d = None
    with open(src, "rb") as fin, open(dst, "wb") as fout:
        reader = make_reader(fin)
        writer = Writer(fout)
        writer.start(profile="ros2", library="test")
        schemas: dict[str, int] = {}
        channels: dict[str, int] = {}

        def channel(topic: str, msgtype: str) -> int:
            if msgtype not in schemas:
                schemas[msgtype] = writer.register_schema(msgtype, "ros2msg", rosmsg.msgdef(msgtype).encode())
            if topic not in channels:
                channels[topic] = writer.register_channel(topic, "cdr", schemas[msgtype])
            return channels[topic]

        schema, _, m = next(reader.iter_messages(topics=["/head/color/camera_info"]))
        K_c = np.asarray(rosmsg.deserialize(m.data, schema.name).k, dtype=np.float64).reshape(3, 3)
        for schema, ch, m in reader.iter_messages():
            data = m.data
            if ch.topic == "/tf_static":
                msg = rosmsg.deserialize(m.data, schema.name)
                msg.transforms.append(rosmsg.transform_stamped(
                    "head_camera_optical_frame", "head_depth_optical_frame", make_transform(R_c_d, [0.0, 0.0, 0.0]),
                    rosmsg.stamp_ns(msg.transforms[0].header.stamp)))
                data = rosmsg.serialize(msg, schema.name)
            if ch.topic == "/head/depth/image_raw":
                img = rosmsg.deserialize(m.data, schema.name)
                full = np.frombuffer(bytes(img.data), dtype=np.uint16).reshape(img.height, img.width)
                h, w = img.height // 2, img.width // 2
                # Depth pixel (i, j) looks along colour pixel (2i + 1, 2j + 1)'s ray, turned by R_c_d.
                K_d = np.array([[K_c[0, 0] / 2, 0, (K_c[0, 2] - 1) / 2], [0, K_c[1, 1] / 2, (K_c[1, 2] - 1) / 2],
                                [0, 0, 1]])
                jj, ii = np.mgrid[0:h, 0:w].astype(np.float64)
                rays_d = np.stack([(ii - K_d[0, 2]) / K_d[0, 0], (jj - K_d[1, 2]) / K_d[1, 1], np.ones_like(ii)], -1)
                rays_c = rays_d @ R_c_d.T
                uc = np.rint(K_c[0, 0] * rays_c[..., 0] / rays_c[..., 2] + K_c[0, 2]).astype(int)
                vc = np.rint(K_c[1, 1] * rays_c[..., 1] / rays_c[..., 2] + K_c[1, 2]).astype(int)
                inside = (uc >= 0) & (uc < img.width) & (vc >= 0) & (vc < img.height)
                z_c = np.where(inside, full[np.clip(vc, 0, img.height - 1), np.clip(uc, 0, img.width - 1)], 0) / 1000.0
                # The colour pixel's 3D point, expressed in the depth frame: its z is the depth pixel's value.
                pts_c = np.stack([(uc - K_c[0, 2]) / K_c[0, 0] * z_c, (vc - K_c[1, 2]) / K_c[1, 1] * z_c, z_c], -1)
                z_d = (pts_c @ R_c_d)[..., 2]
                mm = np.clip(np.rint(z_d * 1000.0), 0, 65535).astype(np.uint16)
                mm[~inside | (z_c <= 0)] = 0
                stamp = rosmsg.stamp_ns(img.header.stamp)
                data = rosmsg.serialize(rosmsg.image(stamp, "head_depth_optical_frame", "16UC1", mm), schema.name)
                info = rosmsg.camera_info(stamp, "head_depth_optical_frame", w, h, K_d)
                writer.add_message(channel("/head/depth/camera_info", "sensor_msgs/msg/CameraInfo"), m.log_time,
                                   rosmsg.serialize(info, "sensor_msgs/msg/CameraInfo"), m.publish_time)
            writer.add_message(channel(ch.topic, schema.name), m.log_time, data, m.publish_time)
        for rec in reader.iter_metadata():
            writer.add_metadata(rec.name, dict(rec.metadata))
        writer.finish()
    assert K_d is not None
    return K_d


@pytest.fixture(scope="module")
def registered_log(sim_log: Callable[..., Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    src = sim_log()
    dst = tmp_path_factory.mktemp("registered") / "depth_own_k.mcap"
    _rewrite_depth(src, dst, rpy_to_matrix((0.0, 0.035, 0.0)))
    return dst


def test_sim_log_with_depth_of_its_own_k_and_frame(registered_log: Path, sim_log: Callable[..., Path],
                                                   tmp_path: Path) -> None:
    from annotator.config import load_pipeline
    from annotator.errors import GeometryError
    from annotator.perception.evaluation import evaluate_objects
    from annotator.stages.ingest import ingest_logs
    from annotator.stages.runner import run_stage
    from annotator.workdir import Workdir
    from tests.conftest import pipeline_for

    base = load_pipeline(pipeline_for("food_preparation"))
    head = dataclasses.replace(base.cameras["head"], depth_info="/head/depth/camera_info",
                               depth_frame="head_depth_optical_frame")
    cfg = dataclasses.replace(base, cameras={**base.cameras, "head": head})

    def graph(log: Path, cfg, name: str):  # type: ignore[no-untyped-def]
        work = Workdir(tmp_path / name)
        ((episode, _),) = list(ingest_logs([log], cfg, work))
        for stage in ("align", "graph"):
            run_stage(stage, episode, cfg, work)
        return work, episode

    work, episode = graph(registered_log, cfg, "registered")
    ours = evaluate_objects(work, episode).summary(False)
    ref_work, ref_ep = graph(sim_log(), base, "reference")
    ref = evaluate_objects(ref_work, ref_ep).summary(False)
    assert ours["n"] >= 0.95 * ref["n"] and ours["invalid"] == 0
    # A quarter of the depth pixels, seen through their own K and frame: about as close to the truth as the
    # colour-registered original (160x120: 4.7 mm median, registered 80x60: 8.3 mm).
    assert ours["median_mm"] < 2 * ref["median_mm"] + 2.0 and ours["median_mm"] < 12.0, (ours, ref)
    # The depth K alone, the 2 degree turn of its frame ignored: clearly worse.
    no_frame = dataclasses.replace(cfg, cameras={**cfg.cameras, "head": dataclasses.replace(head, depth_frame="")})
    nf_work, nf_ep = graph(registered_log, no_frame, "no_frame")
    assert evaluate_objects(nf_work, nf_ep).summary(False)["median_mm"] > ours["median_mm"] + 4.0  # 14.5 mm

    # The depth's own CameraInfo is kept, and the shards say what the depth is: its own K and frame.
    info = json.loads((work.episode_dir(episode) / "ingest" / "camera_info.json").read_text())
    w, h = info["head"]["width"], info["head"]["height"]
    assert (info["head.depth"]["width"], info["head.depth"]["height"]) == (w // 2, h // 2)
    assert info["head.depth"]["K"][0] == pytest.approx(info["head"]["K"][0] / 2)
    from annotator.shards.builder import build_shards

    run_stage("cot", episode, cfg, work)
    build_shards(work, cfg, [episode], tmp_path / "S")
    meta = json.loads((tmp_path / "S" / "meta" / "info.json").read_text())["cameras"]["head"]
    assert meta["depth"]["shape"] == [h // 2, w // 2] and meta["depth"]["frame"] == "head_depth_optical_frame"
    assert meta["depth"]["K"] == info["head.depth"]["K"] and meta["K"] == info["head"]["K"]

    # The same log without depth_info: a depth image half the colour's size is a one-line error.
    shutil.rmtree(tmp_path / "registered")
    bare = base
    with pytest.raises(GeometryError, match=rf"is {w // 2}x{h // 2} but its colour image {w}x{h}.*depth_info") as err:
        graph(registered_log, bare, "bare")
    assert "\n" not in str(err.value)
