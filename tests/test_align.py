"""The align stage on ingest-shaped episodes (written here as real Parquet tables) and on simulated logs.

The synthetic episodes know their truth: every camera renders at the same instants (render index k at
``t0 + k·P``), the header stamps jitter around them, some renders are dropped, and the joints follow a
known smooth trajectory sampled at 150 Hz with a phase of its own.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from annotator import artifacts
from annotator.config import PipelineConfig, load_pipeline
from annotator.errors import AlignmentError, StampError
from annotator.schemas import check_table, schema
from annotator.stages import align
from annotator.stages.runner import run_stage
from annotator.workdir import Workdir
from tests.conftest import PIPELINES, REALDATA, ROOT

EP = "ep0"
EPOCH = 1_765_000_000_000_000_000
PERIOD = 33_333_333
CTL = 150.0


@pytest.fixture(scope="module")
def cfg() -> PipelineConfig:
    return load_pipeline(PIPELINES / "sim_food_preparation.toml")


# ----------------------------------------------------------------------------- ingest-shaped episodes
def write_images(path: Path, header: np.ndarray, log: np.ndarray, frame_ids: list[str] | None = None) -> None:
    n = len(header)
    table = pa.table(
        {
            "stamp_ns": pa.array(header, pa.int64()),
            "log_time_ns": pa.array(log, pa.int64()),
            "frame_id": pa.array(frame_ids or ["cam"] * n, pa.string()),
            "encoding": pa.array(["jpeg"] * n, pa.string()),
            "width": pa.array([4] * n, pa.int32()),
            "height": pa.array([3] * n, pa.int32()),
            "step": pa.array([0] * n, pa.int32()),
            "log_seq": pa.array([0] * n, pa.int32()),
            "size": pa.array([2] * n, pa.int64()),
            "data": pa.array([b"\xff\xd8"] * n, pa.binary()),
        },
        schema=schema("ingest_image"),
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)


def write_joints(path: Path, header: np.ndarray, log: np.ndarray, names: list[list[str]],
                 positions: list[list[float]], frame_ids: list[str] | None = None) -> None:
    n = len(header)
    table = pa.table(
        {
            "stamp_ns": pa.array(header, pa.int64()),
            "log_time_ns": pa.array(log, pa.int64()),
            "frame_id": pa.array(frame_ids or [""] * n, pa.string()),
            "name": pa.array(names, pa.list_(pa.string())),
            "position": pa.array(positions, pa.list_(pa.float64())),
            "velocity": pa.array([[]] * n, pa.list_(pa.float64())),
            "effort": pa.array([[]] * n, pa.list_(pa.float64())),
        },
        schema=schema("ingest_joints"),
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)


def write_poses(path: Path, header: np.ndarray, log: np.ndarray) -> None:
    n = len(header)
    table = pa.table(
        {
            "stamp_ns": pa.array(header, pa.int64()),
            "log_time_ns": pa.array(log, pa.int64()),
            "frame_id": pa.array(["base_link"] * n, pa.string()),
            "position": pa.array([[[0.0, 0.0, 0.0]]] * n, schema("ingest_poses").field("position").type),
            "orientation_xyzw": pa.array([[[0.0, 0.0, 0.0, 1.0]]] * n,
                                         schema("ingest_poses").field("orientation_xyzw").type),
        },
        schema=schema("ingest_poses"),
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)


def trajectory(t_ns: np.ndarray, n_joints: int) -> np.ndarray:
    """The true joint trajectory: slow sinusoids (a 150 Hz linear interpolation error ~3e-5 rad)."""
    s = (np.asarray(t_ns, np.int64) - EPOCH).astype(np.float64) * 1e-9
    j = np.arange(n_joints)
    return 0.5 * np.sin(2 * np.pi * (0.3 + 0.05 * j)[None, :] * s[:, None] + j[None, :])


@dataclasses.dataclass
class Episode:
    renders: int
    # render index of every logged frame, per camera
    kept: dict[str, np.ndarray]
    # header stamp of every render (also dropped ones), per camera
    header: dict[str, np.ndarray]
    joint_t: np.ndarray
    command_t: np.ndarray


def make_episode(work: Workdir, cfg: PipelineConfig, seed: int = 0, renders: int = 60,
                 drop: float = 0.1, edit: Callable[[dict[str, tuple[np.ndarray, np.ndarray]]], None] | None = None,
                 joint_names: Callable[[int, list[str]], list[str]] | None = None) -> Episode:
    """Write an ingest-shaped episode and mark its ingest done. ``edit`` may change any stream's
    (header, log) stamps before writing; ``joint_names`` the names of joint message i."""
    rng = np.random.default_rng(seed)
    streams = work.stage_dir(EP, "ingest") / "streams"
    if streams.parent.exists():
        shutil.rmtree(streams.parent)
    instants = EPOCH + 5_000_000 + np.arange(renders, dtype=np.int64) * PERIOD
    stamps: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    kept: dict[str, np.ndarray] = {}
    header_all: dict[str, np.ndarray] = {}
    for cam in cfg.cameras:
        keep = rng.random(renders) >= drop
        keep[0] = keep[-1] = True
        header = instants + rng.integers(-300_000, 300_000, size=renders)  # ±0.3 ms jitter
        log = header + rng.integers(1_000_000, 8_000_000, size=renders)  # transport delay
        kept[cam], header_all[cam] = np.flatnonzero(keep), header
        for kind in ("rgb", "depth", "segmentation"):
            stamps[f"{cam}.{kind}"] = (header[keep], log[keep])
        stamps[f"{cam}.truth"] = (instants.copy(), instants + 2_000_000)
    stamps["truth_object_poses"] = (instants.copy(), instants + 1_000_000)
    # 150 Hz joint streams, not phase-locked, covering the frames with a margin.
    ctl = int(1e9 / CTL)
    joint_t = EPOCH + 1_234_567 + np.arange(int((renders + 2) * PERIOD / ctl), dtype=np.int64) * ctl
    stamps["joint_state"] = (joint_t, joint_t + 500_000)
    command_t = joint_t + 2_100_000
    stamps["joint_command"] = (command_t, command_t + 400_000)
    if edit is not None:
        edit(stamps)
    for name, (h, lg) in stamps.items():
        if name in ("joint_state", "joint_command"):
            continue
        path = streams / f"{name}.parquet"
        if name == "truth_object_poses":
            write_poses(path, h, lg)
        elif name.endswith(".truth"):
            q = trajectory(h, len(cfg.robot.joints)).tolist()
            write_joints(path, h, lg, [list(cfg.robot.joints)] * len(h), q, [str(i) for i in range(len(h))])
        else:
            write_images(path, h, lg)
    joints = list(cfg.robot.joints)
    extra = ["left_finger_joint2", "right_finger_joint2"]
    for name, offset in (("joint_state", 0.0), ("joint_command", 0.01)):
        h, lg = stamps[name]
        q = trajectory(h, len(joints)) + offset
        names, pos = [], []
        for i in range(len(h)):
            nm = joint_names(i, joints + extra) if joint_names else list(reversed(joints + extra))
            names.append(nm)
            pos.append([float(q[i, joints.index(x)]) if x in joints else 0.02 for x in nm])
        write_joints(streams / f"{name}.parquet", h, lg, names, pos)
    work.mark_done(EP, "ingest", "test", f"seed{seed}", {})
    return Episode(renders, kept, header_all, stamps["joint_state"][0], stamps["joint_command"][0])


def frames(work: Workdir) -> pa.Table:
    return artifacts.read_frames(work.stage_dir(EP, "align") / artifacts.FRAMES_FILE)


def col(table: pa.Table, name: str) -> np.ndarray:
    c = table[name].combine_chunks()
    if isinstance(c.type, pa.FixedSizeListType):
        size = c.type.list_size
        inner = c.values
        if isinstance(inner.type, pa.FixedSizeListType):
            return np.asarray(inner.values.to_numpy(zero_copy_only=False)).reshape(len(c), size, -1)
        return np.asarray(inner.to_numpy(zero_copy_only=False)).reshape(len(c), size)
    return np.asarray(c.to_numpy(zero_copy_only=False))


# ----------------------------------------------------------------------------- synthetic episodes
def test_pairs_by_render_flags_drops_and_interpolates(tmp_path: Path, cfg: PipelineConfig) -> None:
    work = Workdir(tmp_path)
    ep = make_episode(work, cfg, joint_names=lambda i, names: names[i % 3:] + names[:i % 3])
    stats = run_stage("align", EP, cfg, work).stats
    t = frames(work)
    check_table(t, schema("align_frames"), "frames")
    head = ep.kept["head"]
    assert t.num_rows == head.size == stats["frames"]
    ref = col(t, "stamp_ns")
    np.testing.assert_array_equal(ref, ep.header["head"][head])
    for cam in ("left_wrist", "right_wrist"):
        valid, rows = col(t, f"{cam}.rgb.valid"), t[f"{cam}.rgb.row"].to_pylist()
        for i, render in enumerate(head):
            if render in ep.kept[cam]:
                assert valid[i] and ep.kept[cam][rows[i]] == render
            else:
                assert not valid[i] and rows[i] is None, f"frame {i}: wrist render {render} was dropped"
        assert (col(t, f"{cam}.depth.valid") == valid).all()
    # The head truth stream (every render) pairs with the render the head frame came from.
    assert (np.array(t["head.truth.row"].to_pylist()) == head).all()
    state = col(t, "state")
    assert col(t, "state.valid").all()
    np.testing.assert_allclose(state, trajectory(ref, 16), atol=2e-4)  # vs the stream's own curve
    truth_at_render = trajectory(EPOCH + 5_000_000 + head.astype(np.int64) * PERIOD, 16)
    np.testing.assert_allclose(state, truth_at_render, atol=1e-3)  # the header jitter is 0.3 ms
    required = np.ones(t.num_rows, bool)
    for cam in cfg.cameras:
        required &= col(t, f"{cam}.rgb.valid") & col(t, f"{cam}.depth.valid")
    assert (col(t, "valid") == (required & col(t, "state.valid") & col(t, "command.valid"))).all()
    assert not col(t, "valid").all() and col(t, "valid").any()

    rep = json.loads((work.stage_dir(EP, "align") / artifacts.REPORT_FILE).read_text())
    assert rep == stats["report"]
    for cam in cfg.cameras:
        s = rep["streams"][f"{cam}.rgb"]
        assert s["dropped"] == ep.renders - ep.kept[cam].size
        assert s["rate_hz"] == pytest.approx(30.0, abs=0.5)
        assert s["offset_ms"]["max"] <= 0.6
    assert rep["state"]["rate_hz"] == pytest.approx(150.0, abs=0.5)
    assert rep["warnings"] == [] or all("no command" not in w for w in rep["warnings"])
    assert any("left_wrist.rgb" in line for line in stats["summary_lines"])


def test_commands_in_effect_and_blocks(tmp_path: Path, cfg: PipelineConfig) -> None:
    work = Workdir(tmp_path)
    ep = make_episode(work, cfg, drop=0.2)
    run_stage("align", EP, cfg, work)
    t = frames(work)
    ref = col(t, "stamp_ns")
    c_t = ep.command_t
    k = artifacts.frame_meta(t)["block_k"]
    block, mask, bstamps = col(t, "command.block"), col(t, "command.block_mask"), col(t, "command.block_stamps_ns")
    assert block.shape == (t.num_rows, k, 16)
    counts = mask.sum(axis=1)
    assert k == counts.max()
    cmd_truth = trajectory(c_t, 16) + 0.01
    for i in range(t.num_rows - 1):
        inside = np.flatnonzero((c_t > ref[i]) & (c_t <= ref[i + 1]))
        np.testing.assert_array_equal(bstamps[i][mask[i]], c_t[inside])
        np.testing.assert_allclose(block[i][mask[i]], cmd_truth[inside])
    assert counts[-1] == 0
    # A dropped head frame doubles the interval: those blocks hold ~10 samples, the others ~5.
    assert set(counts[:-1].tolist()) <= {4, 5, 6, 9, 10, 11, 14, 15, 16}
    effect = np.searchsorted(c_t, ref, side="right") - 1
    np.testing.assert_array_equal(col(t, "command.stamp_ns"), c_t[effect])
    np.testing.assert_allclose(col(t, "command"), cmd_truth[effect])


def test_joint_gaps_and_edges_are_refused(tmp_path: Path, cfg: PipelineConfig) -> None:
    work = Workdir(tmp_path)
    hole = (EPOCH + 600_000_000, EPOCH + 700_000_000)

    def edit(s: dict[str, tuple[np.ndarray, np.ndarray]]) -> None:
        h, lg = s["joint_state"]
        keep = ((h < hole[0]) | (h > hole[1])) & (h > EPOCH + 100_000_000)  # starts after the first frames
        s["joint_state"] = (h[keep], lg[keep])

    ep = make_episode(work, cfg, drop=0.0, edit=edit)
    run_stage("align", EP, cfg, work)
    t = frames(work)
    ref, valid, gap = col(t, "stamp_ns"), col(t, "state.valid"), t["state.gap_ns"].to_pylist()
    jt = ep.joint_t[((ep.joint_t < hole[0]) | (ep.joint_t > hole[1])) & (ep.joint_t > EPOCH + 100_000_000)]
    for i, r in enumerate(ref):
        if r < jt[0]:
            assert not valid[i] and gap[i] is None
            continue
        lo, hi = jt[jt <= r][-1], jt[jt >= r][0]
        assert gap[i] == hi - lo
        assert valid[i] == (hi - lo <= 20_000_000)
    assert (~valid).sum() > 3 + 2 and not col(t, "valid")[~valid].any()
    assert np.isnan(col(t, "state")[~valid]).all()


@pytest.mark.parametrize("mode", ["previous", "nearest"])
def test_state_modes(tmp_path: Path, cfg: PipelineConfig, mode: str) -> None:
    work = Workdir(tmp_path)
    ep = make_episode(work, cfg, drop=0.0)
    c = dataclasses.replace(cfg, align=dataclasses.replace(cfg.align, state=mode))  # type: ignore[arg-type]
    align.run(EP, c, work)
    t = frames(work)
    ref, jt = col(t, "stamp_ns"), ep.joint_t
    lo = np.searchsorted(jt, ref, side="right") - 1
    pick = lo if mode == "previous" else np.where(jt[lo + 1] - ref < ref - jt[lo], lo + 1, lo)
    np.testing.assert_allclose(col(t, "state"), trajectory(jt[pick], 16))


def test_out_of_order_wrist_stream_is_sorted(tmp_path: Path, cfg: PipelineConfig) -> None:
    work = Workdir(tmp_path)

    def edit(s: dict[str, tuple[np.ndarray, np.ndarray]]) -> None:
        h, lg = s["left_wrist.rgb"]
        perm = np.arange(h.size)
        perm[[3, 4]] = perm[[4, 3]]
        s["left_wrist.rgb"] = (h[perm], lg[perm])

    ep = make_episode(work, cfg, drop=0.0, edit=edit)
    stats = align.run(EP, cfg, work)
    t = frames(work)
    rows = np.array(t["left_wrist.rgb.row"].to_pylist())
    expect = np.arange(ep.renders)
    expect[[3, 4]] = expect[[4, 3]]
    np.testing.assert_array_equal(rows, expect)
    assert stats["report"]["streams"]["left_wrist.rgb"]["out_of_order"] == 1
    assert any("out of order" in w for w in stats["report"]["warnings"])


def test_stamp_errors_name_file_topic_and_row(tmp_path: Path, cfg: PipelineConfig) -> None:
    work = Workdir(tmp_path)

    def dup_ref(s: dict[str, tuple[np.ndarray, np.ndarray]]) -> None:
        h, lg = s["head.rgb"]
        h = h.copy()
        h[7] = h[6]
        s["head.rgb"] = (h, lg)

    make_episode(work, cfg, drop=0.0, edit=dup_ref)
    with pytest.raises(StampError, match=r"head\.rgb\.parquet: topic /head/color/image_raw/compressed: .* row 7"):
        align.run(EP, cfg, work)

    def back_ref(s: dict[str, tuple[np.ndarray, np.ndarray]]) -> None:
        h, lg = s["head.rgb"]
        perm = np.arange(h.size)
        perm[[10, 11]] = perm[[11, 10]]
        s["head.rgb"] = (h[perm], lg)  # the header stamps swap, the log times still increase

    make_episode(work, cfg, drop=0.0, edit=back_ref)
    with pytest.raises(StampError, match=r"row 11 .* goes back from row 10"):
        align.run(EP, cfg, work)
    # On the log clock the same file is fine: its log times increase.
    log_cfg = dataclasses.replace(cfg, streams=dataclasses.replace(cfg.streams, clock="log"))
    align.run(EP, log_cfg, work)

    def dup_wrist(s: dict[str, tuple[np.ndarray, np.ndarray]]) -> None:
        h, lg = s["right_wrist.depth"]
        h = h.copy()
        h[20] = h[12]
        s["right_wrist.depth"] = (h, lg)

    make_episode(work, cfg, drop=0.0, edit=dup_wrist)
    with pytest.raises(StampError, match=r"topic /right_wrist/depth/image_raw: rows 12 and 20 have the same"):
        align.run(EP, cfg, work)
    # The failed run left the previous (log-clock) output in place and no temporary folder.
    assert sorted(p.name for p in work.episode_dir(EP).iterdir()) == ["align", "ingest"]
    assert artifacts.frame_meta(frames(work))["clock"] == "log"


def test_missing_joint_and_no_overlap_are_alignment_errors(tmp_path: Path, cfg: PipelineConfig) -> None:
    work = Workdir(tmp_path)
    make_episode(work, cfg, joint_names=lambda i, names: [n for n in names if n != "right_joint4"])
    with pytest.raises(AlignmentError, match=r"joint_state\.parquet: topic /joint_states: joint 'right_joint4'"):
        align.run(EP, cfg, work)

    def shift(name: str) -> Callable[[dict[str, tuple[np.ndarray, np.ndarray]]], None]:
        def edit(s: dict[str, tuple[np.ndarray, np.ndarray]]) -> None:
            h, lg = s[name]
            s[name] = (h + 10**10, lg + 10**10)  # 10 s later: no overlap with the head camera
        return edit

    make_episode(work, cfg, edit=shift("left_wrist.depth"))
    with pytest.raises(AlignmentError, match=r"topic /left_wrist/depth/image_raw .* does not overlap the reference"):
        align.run(EP, cfg, work)
    # An optional stream (segmentation) without overlap is flagged, never paired.
    make_episode(work, cfg, edit=shift("head.segmentation"))
    stats = align.run(EP, cfg, work)
    assert not col(frames(work), "head.segmentation.valid").any()
    assert any("/sim/head/segmentation: does not overlap" in w for w in stats["report"]["warnings"])
    assert col(frames(work), "valid").any()


def test_clock_disagreement_is_warned(tmp_path: Path, cfg: PipelineConfig) -> None:
    work = Workdir(tmp_path)

    def late_log(s: dict[str, tuple[np.ndarray, np.ndarray]]) -> None:
        for name, (h, lg) in list(s.items()):
            s[name] = (h, lg + 3 * 10**9)

    make_episode(work, cfg, edit=late_log)
    stats = align.run(EP, cfg, work)
    assert any("/head/color/image_raw/compressed: header stamps and log time differ by 3.0" in w
               for w in stats["report"]["warnings"])


def test_rerun_is_byte_identical_and_cli_prints_summary(tmp_path: Path, cfg: PipelineConfig) -> None:
    work = Workdir(tmp_path / "w")
    work.save_pipeline(cfg)
    make_episode(work, cfg)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "annotator.cli", "align", "--work", str(work.root)]
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert "reference head.rgb" in out.stdout
    first = {p.name: p.read_bytes() for p in work.stage_dir(EP, "align").iterdir() if p.name != "DONE.json"}
    run_stage("align", EP, cfg, work, force=True)
    second = {p.name: p.read_bytes() for p in work.stage_dir(EP, "align").iterdir() if p.name != "DONE.json"}
    assert first == second and set(first) == {artifacts.FRAMES_FILE, artifacts.REPORT_FILE}
    # A user error is one line on stderr and exit 2.
    make_episode(work, cfg, joint_names=lambda i, names: [n for n in names if n != "left_joint1"])
    out = subprocess.run([*cmd, "--force"], capture_output=True, text=True, env=env, cwd=ROOT)
    assert out.returncode == 2 and out.stderr.count("\n") == 1 and "left_joint1" in out.stderr


# ----------------------------------------------------------------------------- real stamps
REALSENSE = REALDATA / "logs" / "realsense_d4xx_rgbd_test_rs.bag"
RS_COLOR = "/device_0/sensor_1/Color_0/image/data"
RS_DEPTH = "/device_0/sensor_0/Depth_0/image/data"


def realsense_stamps() -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """(header, log) stamps of the RealSense bag's colour and depth images. The payloads carry trailing
    bytes that rosbags refuses, so the header stamp is read from the raw ROS 1 bytes (seq, sec, nsec)."""
    import struct

    from rosbags.rosbag1 import Reader

    out: dict[str, tuple[list[int], list[int]]] = {RS_COLOR: ([], []), RS_DEPTH: ([], [])}
    with Reader(REALSENSE) as reader:
        conns = [c for c in reader.connections if c.topic in out]
        for conn, log_time, raw in reader.messages(connections=conns):
            _seq, sec, nsec = struct.unpack_from("<III", raw, 0)
            out[conn.topic][0].append(sec * 10**9 + nsec)
            out[conn.topic][1].append(log_time)
    return {k: (np.array(h, np.int64), np.array(lg, np.int64)) for k, (h, lg) in out.items()}


def realsense_episode(tmp_path: Path, with_depth: bool) -> tuple[Workdir, PipelineConfig]:
    urdf = ROOT / "sample_data/robots/bimanual_panda/bimanual_panda.urdf"
    tmp_path.mkdir(parents=True, exist_ok=True)
    toml = tmp_path / "realsense.toml"
    depth = f'depth = "{RS_DEPTH}"' if with_depth else ""
    toml.write_text(
        f'name = "realsense"\n[robot]\nurdf = "{urdf}"\nbase_frame = "base_link"\njoints = ["left_joint1"]\n'
        f'end_effectors = ["left_tcp"]\n[cameras.head]\nrgb = "{RS_COLOR}"\n{depth}\n'
        f'frame = "camera_color_optical_frame"\n[streams]\njoint_state = "/joint_states"\n'
        f'truth_object_poses = ""\n[graph]\ncamera = "head"\n'
        + ("" if with_depth else 'depth = "plane"\nsupport_z_m = 0.0\n')  # RGB-only: a depth mode is refused
    )
    cfg = load_pipeline(toml)
    work = Workdir(tmp_path / "w")
    stamps = realsense_stamps()
    streams = work.stage_dir(EP, "ingest") / "streams"
    write_images(streams / "head.rgb.parquet", *stamps[RS_COLOR])
    write_images(streams / "head.depth.parquet", *stamps[RS_DEPTH])
    h = np.arange(stamps[RS_DEPTH][0][0], stamps[RS_COLOR][0][-1] + 50_000_000, 6_666_667, dtype=np.int64)
    write_joints(streams / "joint_state.parquet", h, h - h[0], [["left_joint1"]] * h.size,
                 trajectory(h, 1).tolist())
    work.mark_done(EP, "ingest", "test", "realsense", {})
    return work, cfg


def test_realsense_depth_and_colour_that_never_overlap_are_refused(tmp_path: Path) -> None:
    work, cfg = realsense_episode(tmp_path, with_depth=True)
    with pytest.raises(AlignmentError, match=f"topic {RS_DEPTH} .* does not overlap the reference {RS_COLOR}"):
        align.run(EP, cfg, work)
    work, cfg = realsense_episode(tmp_path / "colour_only", with_depth=False)
    stats = align.run(EP, cfg, work)
    rep = stats["report"]
    assert rep["frames"] == 5 and rep["reference"]["rate_hz"] == pytest.approx(29.2, abs=0.5)
    # Header stamps are Unix epoch, log time starts at 0: the report says so.
    assert any(w.startswith(f"{RS_COLOR}: header stamps and log time differ by -17471413") for w in rep["warnings"])


def test_explicit_tolerance_refuses_farther_partners(tmp_path: Path, cfg: PipelineConfig) -> None:
    work = Workdir(tmp_path)
    make_episode(work, cfg, drop=0.0)
    tight = dataclasses.replace(cfg, align=dataclasses.replace(cfg.align, camera_tolerance_ms=0.2))
    stats = align.run(EP, tight, work)
    t = frames(work)
    assert stats["tolerance_ms"] == 0.2 and artifacts.frame_meta(t)["tolerance_ns"] == 200_000
    dt = np.array(t["left_wrist.rgb.dt_ns"].to_pylist(), dtype=float)
    valid = col(t, "left_wrist.rgb.valid")
    assert (np.abs(dt[valid]) <= 200_000).all() and np.isnan(dt[~valid]).all()
    assert 0 < valid.sum() < t.num_rows  # the ±0.3 ms jitter puts some partners beyond 0.2 ms


# ----------------------------------------------------------------------------- simulated episodes
def sim_streams(work_path: Path) -> tuple[Workdir, str, Path, dict]:
    work = Workdir(work_path)
    (episode,) = work.episodes()
    ingest = work.stage_dir(episode, "ingest")
    meta = json.loads((ingest / "metadata.json").read_text())["sim"]
    return work, episode, ingest / "streams", meta


def read_truth(streams: Path, cam: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A /sim/<c>/truth table: true capture instants, render indices, true joint vectors (config order)."""
    t = pq.read_table(streams / f"{cam}.truth.parquet", columns=["stamp_ns", "frame_id", "position"])
    return (t["stamp_ns"].to_numpy(), np.array([int(x) for x in t["frame_id"].to_pylist()]),
            np.array(t["position"].to_pylist()))


def nearest(stamps: np.ndarray, query: np.ndarray) -> np.ndarray:
    return np.abs(stamps[None, :] - np.asarray(query)[:, None]).argmin(axis=1)


def test_sim_wrist_frames_pair_with_the_render_nearest_in_true_time(staged_work: Callable[..., Path]) -> None:
    """The cameras run on their own clocks (per-camera phase and drift), so a wrist render index is not
    the head's: the truth is the wrist render whose true instant is nearest the head render's."""
    work, episode, streams, meta = sim_streams(staged_work("align"))
    t = artifacts.read_frames(work.stage_dir(episode, "align") / artifacts.FRAMES_FILE)
    tol = artifacts.frame_meta(t)["tolerance_ns"]
    ref = col(t, "stamp_ns")
    h_t, h_render, _ = read_truth(streams, "head")
    h_idx = nearest(h_t, ref)
    assert np.abs(h_t[h_idx] - ref).max() < 2_000_000  # header jitter only: each frame's render is known
    assert not set(h_render[h_idx].tolist()) & set(meta["dropped_frames"]["head"])
    assert t.num_rows == meta["renders"]["head"] - len(meta["dropped_frames"]["head"])
    for cam in ("left_wrist", "right_wrist"):
        w_t, w_render, _ = read_truth(streams, cam)
        true_partner = nearest(w_t, h_t[h_idx])  # over every render, dropped or not
        dist = np.abs(w_t[true_partner] - h_t[h_idx])
        # The simulator triggers the cameras of one robot within a few ms of each other, so the wrist
        # render nearest in true time is the one rendered at the same simulation tick as the head's.
        assert (w_render[true_partner] == h_render[h_idx]).all()
        rgb_t = pq.read_table(streams / f"{cam}.rgb.parquet", columns=["stamp_ns"])["stamp_ns"].to_numpy()
        rows, valid = t[f"{cam}.rgb.row"].to_pylist(), col(t, f"{cam}.rgb.valid")
        dropped = set(meta["dropped_frames"][cam])
        paired = {int(w_render[nearest(w_t, rgb_t[[r]])[0]]) for r in rows if r is not None}
        for i in range(t.num_rows):
            partner = int(w_render[true_partner[i]])
            if valid[i]:
                matched = int(w_render[nearest(w_t, rgb_t[[rows[i]]])[0]])
                if matched != partner:  # allowed only if a closer frame holds that render: then a neighbour
                    assert partner in paired and abs(matched - partner) == 1, (
                        f"{cam} frame {i}: paired render {matched}, nearest is {partner}")
            else:
                # flagged because that render was dropped (or, at the episode's ends, lies beyond tolerance)
                assert partner in dropped or dist[i] > tol - 2_000_000, f"{cam} frame {i} flagged for no reason"
            if partner in dropped:
                assert not valid[i], f"{cam} frame {i}: render {partner} was dropped, yet the frame is paired"
        assert dropped & set(w_render[true_partner].tolist()), "the episode should exercise a dropped wrist frame"
        assert (col(t, f"{cam}.depth.valid") == valid).all()


def test_sim_state_matches_the_true_trajectory(staged_work: Callable[..., Path]) -> None:

    work, episode, streams, _ = sim_streams(staged_work("align"))
    t = artifacts.read_frames(work.stage_dir(episode, "align") / artifacts.FRAMES_FILE)
    ref = col(t, "stamp_ns")
    h_t, _, h_q = read_truth(streams, "head")
    h_idx = nearest(h_t, ref)
    state = col(t, "state")
    assert col(t, "state.valid").all()
    err = np.abs(state - h_q[h_idx])
    # Camera header jitter is clipped at 0.3 ms and joint stamps at 0.05 ms: the interpolated state
    # must match the simulator's true joint vector of the head render to 1e-3 rad on every frame.
    assert err.max() < 1e-3, f"max error {err.max():.2e} rad at frame {int(np.argmax(err.max(axis=1)))}"
    assert np.median(err) < 1e-4


def test_sim_command_blocks_hold_the_samples_between_frames(staged_work: Callable[..., Path]) -> None:
    work, episode, streams, _ = sim_streams(staged_work("align"))
    t = artifacts.read_frames(work.stage_dir(episode, "align") / artifacts.FRAMES_FILE)
    joints = list(artifacts.frame_meta(t)["joints"])
    cmd = pq.read_table(streams / "joint_command.parquet", columns=["stamp_ns", "name", "position"])
    c_t = cmd["stamp_ns"].to_numpy()
    order = np.argsort(c_t, kind="stable")
    c_t = c_t[order]
    c_q = np.array([[dict(zip(n, p, strict=True))[j] for j in joints]
                    for n, p in zip(cmd["name"].to_pylist(), cmd["position"].to_pylist(), strict=True)])[order]
    ref = col(t, "stamp_ns")
    block, mask, bst = col(t, "command.block"), col(t, "command.block_mask"), col(t, "command.block_stamps_ns")
    for i in range(t.num_rows):
        hi = ref[i + 1] if i + 1 < t.num_rows else ref[i]
        inside = np.flatnonzero((c_t > ref[i]) & (c_t <= hi))
        np.testing.assert_array_equal(bst[i][mask[i]], c_t[inside])
        np.testing.assert_array_equal(block[i][mask[i]], c_q[inside])
    assert mask.sum() == np.count_nonzero((c_t > ref[0]) & (c_t <= ref[-1]))
    effect = np.searchsorted(c_t, ref, side="right") - 1
    np.testing.assert_array_equal(col(t, "command"), c_q[effect])


@pytest.mark.slow
def test_sim_formats_give_identical_frame_tables(staged_work: Callable[..., Path]) -> None:
    tables = {}
    for fmt in ("mcap", "rosbag2", "rosbag1"):
        work, episode, _, _ = sim_streams(staged_work("align", fmt=fmt))
        tables[fmt] = (work.stage_dir(episode, "align") / artifacts.FRAMES_FILE).read_bytes()
    assert tables["mcap"] == tables["rosbag2"] == tables["rosbag1"]
