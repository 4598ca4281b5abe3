"""``annotate sim``: simulate teleoperation episodes and write them as real logs (MCAP, ROS 2, ROS 1).

One episode = one scene (objects placed from the seed), one scripted teleoperator run, one log with
the topics of docs/ARCHITECTURE.md ("Topics the simulator writes"). Physics runs at 1500 Hz, control
(joint states, PD targets) at 150 Hz, the three cameras at 30 Hz on their own slightly drifting clocks
with per-camera phase offsets, so no camera frame coincides with a joint sample. Header stamps carry
~0.3 ms jitter, log times a transport delay; ~2 % of the camera frames are dropped (seeded), and the
simulator-only truth topics record every render, dropped or not.
"""

from __future__ import annotations

import heapq
import json
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from annotator.errors import ConfigError

FORMATS = ("mcap", "rosbag2", "rosbag1")
# Camera frame rate and the fraction of frames dropped per camera.
FPS = 30.0
DROP_RATE = 0.02
# Frames at each end of the episode that are never dropped.
KEEP_EDGE_FRAMES = 3
# Header-stamp jitter (std, clip) and transport delays (uniform ranges), nanoseconds.
# Cameras are hardware-stamped (a little jitter), the joint streams carry the controller's tick stamp
# (less); both are well below the 1 ms that would move a joint at 2 rad/s by 2e-3 rad.
JITTER_STD_NS = 100_000
JITTER_CLIP_NS = 300_000
JOINT_JITTER_STD_NS = 20_000
JOINT_JITTER_CLIP_NS = 50_000
IMAGE_DELAY_NS = (5_000_000, 30_000_000)
JOINT_DELAY_NS = (200_000, 2_000_000)
TRUTH_DELAY_NS = 1_000_000
# Camera clock drift (relative, uniform +-) and phase offset range (s) of the first frame.
CLOCK_DRIFT = 2e-4
PHASE_RANGE_S = (0.001, 0.030)
# Phase of the other cameras relative to the first (the reference): the cameras of one robot are
# triggered close together, but not phase-locked to each other or to the 150 Hz stream.
RELATIVE_PHASE_S = 0.005
# Episode start: a realistic Unix epoch (2023-11-14T22:13:20Z) plus a seed-derived offset.
EPOCH_BASE_NS = 1_700_000_000_000_000_000
# JPEG quality of the colour images (compressed_image_transport's default in ROS 1).
JPEG_QUALITY = 80
TASK_INDEX = {"food_preparation": 0, "outfit_selection": 1}


@dataclass(frozen=True)
class SimOptions:
    # Task name: food_preparation or outfit_selection.
    task: str
    # Object availability variant 1, 2 or 3 (the paper's table).
    variant: int
    # Number of episodes (one log each).
    episodes: int
    # Episode length in simulated seconds (the pick and place takes 6 s; longer episodes hold still).
    seconds: float
    # Camera image width in pixels (all three cameras).
    width: int
    # Camera image height in pixels (all three cameras).
    height: int
    # Log format: mcap, rosbag2 or rosbag1.
    fmt: str
    # Seed of placements, clocks and drops.
    seed: int
    # Output folder.
    out: Path
    # MCAP chunk compression (zstd | lz4 | none).
    compression: str = "zstd"

    @classmethod
    def parse(
        cls,
        *,
        task: str,
        variant: int,
        episodes: int,
        seconds: float,
        resolution: str,
        fmt: str,
        seed: int,
        out: Path | str,
    ) -> SimOptions:
        """Validate the ``annotate sim`` options; a ``ConfigError`` names the bad one."""
        if task not in TASK_INDEX:
            raise ConfigError(f"annotate sim: --task '{task}': expected one of {', '.join(TASK_INDEX)}")
        if isinstance(variant, bool) or variant not in (1, 2, 3):
            raise ConfigError(f"annotate sim: --variant {variant!r}: expected 1, 2 or 3")
        if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
            raise ConfigError(f"annotate sim: --episodes {episodes!r}: expected a positive integer")
        if not isinstance(seconds, int | float) or not math.isfinite(seconds) or not 0.5 <= seconds <= 600:
            raise ConfigError(f"annotate sim: --seconds {seconds!r}: expected a number between 0.5 and 600")
        m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", str(resolution))
        if not m:
            raise ConfigError(
                f"annotate sim: --resolution '{resolution}': expected WIDTHxHEIGHT, e.g. 320x240"
            )
        width, height = int(m.group(1)), int(m.group(2))
        if not (16 <= width <= 1920 and 16 <= height <= 1440):
            raise ConfigError(
                f"annotate sim: --resolution '{resolution}': width 16..1920 and height 16..1440"
            )
        if fmt not in FORMATS:
            raise ConfigError(f"annotate sim: --format '{fmt}': expected one of {', '.join(FORMATS)}")
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ConfigError(f"annotate sim: --seed {seed!r}: expected a non-negative integer")
        return cls(
            task=task,
            variant=int(variant),
            episodes=int(episodes),
            seconds=float(seconds),
            width=width,
            height=height,
            fmt=fmt,
            seed=int(seed),
            out=Path(out),
        )

    def episode_name(self, index: int) -> str:
        return f"{self.task}_v{self.variant}_s{self.seed}_e{index:03d}"

    def log_path(self, index: int) -> Path:
        suffix = {"mcap": ".mcap", "rosbag2": "", "rosbag1": ".bag"}[self.fmt]
        return self.out / f"{self.episode_name(index)}{suffix}"


def simulate(opts: SimOptions) -> list[Path]:
    """Simulate ``opts.episodes`` episodes; returns one log path per episode (a rosbag2 is a folder)."""
    from annotator.progress import progress

    opts.out.mkdir(parents=True, exist_ok=True)
    paths = []
    for index in progress(range(opts.episodes), desc="sim", unit="episode", total=opts.episodes):
        paths.append(simulate_episode(opts, index))
    return paths


# ------------------------------------------------------------------------------------- episode


@dataclass
class _Queue:
    """Messages ordered by log time (a small reorder buffer: transport delays are < 35 ms)."""

    writer: Any
    heap: list[tuple[int, int, str, str, Any]] = field(default_factory=list)
    seq: int = 0

    def put(self, topic: str, msgtype: str, log_time_ns: int, msg: Any) -> None:
        heapq.heappush(self.heap, (int(log_time_ns), self.seq, topic, msgtype, msg))
        self.seq += 1

    def flush(self, before_ns: int | None = None) -> None:
        while self.heap and (before_ns is None or self.heap[0][0] < before_ns):
            t, _s, topic, msgtype, msg = heapq.heappop(self.heap)
            self.writer.write(topic, msgtype, t, msg)


@dataclass(frozen=True)
class CameraClock:
    """True capture instants of one camera: physics step of each render, and which ones are dropped."""

    steps: np.ndarray
    dropped: frozenset[int]


def camera_clocks(
    seconds: float, physics_hz: int, rng: np.random.Generator, cameras: list[str]
) -> dict[str, CameraClock]:
    clocks = {}
    first_phase = rng.uniform(*PHASE_RANGE_S)
    for i, cam in enumerate(cameras):
        phase = first_phase if i == 0 else max(0.0, first_phase + rng.uniform(-RELATIVE_PHASE_S, RELATIVE_PHASE_S))
        period = (1.0 + rng.uniform(-CLOCK_DRIFT, CLOCK_DRIFT)) / FPS
        n = int(math.floor((seconds - phase) / period)) + 1
        t = phase + period * np.arange(n)
        steps = np.ceil(t * physics_hz - 1e-9).astype(np.int64)
        # never on a control tick (every 10 physics steps): shift by one step if it falls on one
        steps = np.where(steps % 10 == 0, steps + 1, steps)
        steps = steps[steps <= int(round(seconds * physics_hz))]
        drop = rng.random(len(steps)) < DROP_RATE
        drop[:KEEP_EDGE_FRAMES] = False
        drop[-KEEP_EDGE_FRAMES:] = False
        clocks[cam] = CameraClock(steps, frozenset(int(i) for i in np.flatnonzero(drop)))
    return clocks


def intrinsics(width: int, height: int, fovy_deg: float) -> np.ndarray:
    """K (3x3) of a MuJoCo camera: square pixels, pixel centres at integer coordinates."""
    f = 0.5 * height / math.tan(math.radians(fovy_deg) / 2.0)
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def _rel(xpos: np.ndarray, xmat: np.ndarray, b_parent: int, b_child: int) -> np.ndarray:
    """T_parent_child from world poses of two bodies."""
    rp, rc = xmat[b_parent].reshape(3, 3), xmat[b_child].reshape(3, 3)
    T = np.eye(4)
    T[:3, :3] = rp.T @ rc
    T[:3, 3] = rp.T @ (xpos[b_child] - xpos[b_parent])
    return T


def simulate_episode(opts: SimOptions, index: int) -> Path:
    """Simulate one episode and write its log; returns the log path."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import cv2
    import mujoco

    from annotator import rosmsg
    from annotator.sim import teleop
    from annotator.sim.render import SceneRenderer
    from annotator.sim.scene import ARM_JOINTS, ARMS, CAMERAS, CONTROL_HZ, PHYSICS_HZ, ZFAR_M, build_scene
    from annotator.sim.tasks import get_task, sample_layout
    from annotator.sim.writers import open_log_writer

    task = get_task(opts.task)
    ss = np.random.SeedSequence([opts.seed, TASK_INDEX[opts.task], opts.variant, index])
    rng_layout, rng_clock, rng_noise = (np.random.default_rng(s) for s in ss.spawn(3))
    layout = sample_layout(task, opts.variant, rng_layout)
    scene = build_scene(task, layout, opts.width, opts.height)
    model = scene.model
    data = mujoco.MjData(model)
    plan = teleop.make_plan(task, layout)
    ik = teleop.ArmIK(scene)

    # initial state: both arms at home (IK from the ready posture), fingers open
    qcmd = teleop.home_arms(scene, data, ik)

    cams = list(CAMERAS)
    clocks = camera_clocks(opts.seconds, PHYSICS_HZ, rng_clock, cams)
    sub = PHYSICS_HZ // CONTROL_HZ
    n_ticks = int(round(opts.seconds * CONTROL_HZ)) + 1
    start_ns = (
        EPOCH_BASE_NS
        + opts.seed * 86_400_000_000_000
        + index * 3_600_000_000_000
        + int(rng_clock.integers(0, 1_000_000_000))
    )

    def true_ns(step: int) -> int:
        return start_ns + (step * 1_000_000_000) // PHYSICS_HZ

    def jitter(std: int = JITTER_STD_NS, clip: int = JITTER_CLIP_NS) -> int:
        return int(np.clip(rng_noise.normal(0.0, std), -clip, clip))

    def delay(rng_range: tuple[int, int]) -> int:
        return int(rng_noise.integers(rng_range[0], rng_range[1]))

    # names: the config order (16) and the published order (18: right arm first, mimic joints included)
    cfg_names = scene.joint_names
    pub_names = [
        f"{a}_{j}" for a in ("right", "left") for j in (*ARM_JOINTS, "finger_joint", "finger_joint2")
    ]
    pub_q = np.array([scene.qpos_adr[n] for n in pub_names])
    pub_v = np.array([scene.dof_adr[n] for n in pub_names])
    cfg_q = np.array([scene.qpos_adr[n] for n in cfg_names])
    labels = scene.labels
    seg_labels = {str(v): k for k, v in scene.seg_ids.items()}
    K = {c: intrinsics(opts.width, opts.height, scene.fovy_deg[c]) for c in cams}
    frames = {c: CAMERAS[c][0] for c in cams}

    metadata = {
        "episode": opts.episode_name(index),
        "task": task.name,
        "variant": opts.variant,
        "instruction": task.instruction,
        "seed": opts.seed,
        "episode_index": index,
        "objects": [
            {"label": lab, "segmentation_id": scene.seg_ids[lab], "size": list(task.spec(lab).size)}
            for lab in labels
        ],
        "objects_present": [lab for lab in labels if lab != task.destination.label],
        "destination": task.destination.label,
        "targets": list(task.targets),
        "assignments": dict(plan.assignments),
        "segmentation_labels": seg_labels,
        "dropped_frames": {c: sorted(clocks[c].dropped) for c in cams},
        "renders": {c: len(clocks[c].steps) for c in cams},
        "resolution": [opts.width, opts.height],
        "fps": FPS,
        "control_hz": CONTROL_HZ,
        "physics_hz": PHYSICS_HZ,
        "seconds": opts.seconds,
        "start_ns": start_ns,
        "cameras": {c: {"frame": frames[c], "fovy_deg": scene.fovy_deg[c]} for c in cams},
        "joint_names": cfg_names,
        "initial_poses": {p.label: {"xyz": list(p.xyz), "yaw": p.yaw} for p in layout},
    }
    meta_json = json.dumps(metadata, sort_keys=True)

    # schedule: control ticks and renders, by physics step (ticks first at equal steps)
    schedule: list[tuple[int, int, str, int]] = [(k * sub, 0, "", k) for k in range(n_ticks)]
    for ci, c in enumerate(cams):
        schedule += [(int(s), 1 + ci, c, n) for n, s in enumerate(clocks[c].steps)]
    schedule.sort()

    renderer = SceneRenderer(model, opts.width, opts.height)
    events = list(plan.events)
    path = opts.log_path(index)
    with open_log_writer(path, opts.fmt, opts.compression) as writer:  # type: ignore[arg-type]
        writer.set_metadata("episode", {"json": meta_json})
        q = _Queue(writer)
        q.put("/episode_metadata", "std_msgs/msg/String", start_ns, rosmsg.string(meta_json))
        xpos, xmat = data.xpos, data.xmat
        base = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "base_link")
        bid = {
            n: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n)
            for n in (
                "head_camera_optical_frame",
                "left_hand",
                "right_hand",
                "left_wrist_camera_optical_frame",
                "right_wrist_camera_optical_frame",
            )
        }
        tfs = [
            (
                "base_link",
                "head_camera_optical_frame",
                _rel(xpos, xmat, base, bid["head_camera_optical_frame"]),
                start_ns,
            )
        ]
        for arm in ARMS:
            tfs.append(
                (
                    f"{arm}_hand",
                    f"{arm}_wrist_camera_optical_frame",
                    _rel(xpos, xmat, bid[f"{arm}_hand"], bid[f"{arm}_wrist_camera_optical_frame"]),
                    start_ns,
                )
            )
        q.put("/tf_static", "tf2_msgs/msg/TFMessage", start_ns, rosmsg.tf_message(tfs))

        step = 0
        for target_step, kind, cam, n in schedule:
            if target_step > step:
                mujoco.mj_step(model, data, nstep=target_step - step)
                step = target_step
            t_ns = true_ns(step)
            if kind == 0:
                t = n / CONTROL_HZ
                hs = t_ns + jitter(JOINT_JITTER_STD_NS, JOINT_JITTER_CLIP_NS)
                effort = data.qfrc_actuator[pub_v]
                q.put(
                    "/joint_states",
                    "sensor_msgs/msg/JointState",
                    hs + delay(JOINT_DELAY_NS),
                    rosmsg.joint_state(hs, pub_names, data.qpos[pub_q], data.qvel[pub_v], effort),
                )
                while events and events[0].t <= t + 1e-9:
                    e = events.pop(0)
                    if e.attach:
                        teleop.attach(model, data, scene, e.arm, e.label)
                    else:
                        teleop.detach(data, scene, e.arm, e.label)
                cmd: dict[str, float] = {}
                grips = teleop.tick_commands(plan, ik, qcmd, t)
                for arm in ARMS:
                    grip = grips[arm]
                    for j, v in zip(ARM_JOINTS, qcmd[arm], strict=True):
                        data.ctrl[scene.actuator[f"{arm}_{j}"]] = v
                        cmd[f"{arm}_{j}"] = float(v)
                    data.ctrl[scene.actuator[f"{arm}_finger_joint"]] = grip
                    cmd[f"{arm}_finger_joint"] = cmd[f"{arm}_finger_joint2"] = float(grip)
                hc = t_ns + jitter(JOINT_JITTER_STD_NS, JOINT_JITTER_CLIP_NS)
                q.put(
                    "/joint_commands",
                    "sensor_msgs/msg/JointState",
                    hc + delay(JOINT_DELAY_NS),
                    rosmsg.joint_state(hc, pub_names, [cmd[nm] for nm in pub_names]),
                )
            else:
                q.put(
                    f"/sim/{cam}/truth",
                    "sensor_msgs/msg/JointState",
                    t_ns + TRUTH_DELAY_NS,
                    rosmsg.joint_state(t_ns, cfg_names, data.qpos[cfg_q], frame_id=str(n)),
                )
                if cam == "head":
                    pos = np.array([data.xpos[scene.body_ids[lab]] for lab in labels])
                    quat = np.array([data.xquat[scene.body_ids[lab]][[1, 2, 3, 0]] for lab in labels])
                    q.put(
                        "/sim/truth/object_poses",
                        "geometry_msgs/msg/PoseArray",
                        t_ns + TRUTH_DELAY_NS,
                        rosmsg.pose_array(t_ns, "base_link", pos, quat),
                    )
                if n not in clocks[cam].dropped:
                    rgb, depth_mm, seg = render_camera(renderer, data, scene, cam, ZFAR_M)
                    ok, jpg = cv2.imencode(".jpg", rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
                    if not ok:  # pragma: no cover - OpenCV always encodes an RGB array
                        raise RuntimeError("JPEG encoding failed")
                    hs = t_ns + jitter()
                    fr = frames[cam]
                    q.put(
                        f"/{cam}/color/image_raw/compressed",
                        "sensor_msgs/msg/CompressedImage",
                        hs + delay(IMAGE_DELAY_NS),
                        rosmsg.compressed_image(hs, fr, "jpeg", jpg.reshape(-1)),
                    )
                    q.put(
                        f"/{cam}/depth/image_raw",
                        "sensor_msgs/msg/Image",
                        hs + delay(IMAGE_DELAY_NS),
                        rosmsg.image(hs, fr, "16UC1", depth_mm),
                    )
                    q.put(
                        f"/{cam}/color/camera_info",
                        "sensor_msgs/msg/CameraInfo",
                        hs + delay(IMAGE_DELAY_NS),
                        rosmsg.camera_info(hs, fr, opts.width, opts.height, K[cam]),
                    )
                    q.put(
                        f"/sim/{cam}/segmentation",
                        "sensor_msgs/msg/Image",
                        hs + delay(IMAGE_DELAY_NS),
                        rosmsg.image(hs, fr, "mono16", seg),
                    )
            q.flush(before_ns=t_ns - 2 * JITTER_CLIP_NS)
        q.flush()
    renderer.close()
    return path


def render_camera(
    renderer: Any, data: Any, scene: Any, cam: str, zfar_m: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """RGB (H, W, 3) uint8, depth uint16 millimetres (0 = no return) and instance ids uint16.

    ``renderer`` is an ``annotator.sim.render.SceneRenderer`` of the scene's model.
    """
    rgb, depth, geom = renderer.render(data, scene.camera_ids[cam])
    mm = np.rint(depth.astype(np.float64) * 1000.0)
    mm[(depth >= zfar_m * 0.999) | ~np.isfinite(depth)] = 0
    depth_mm = np.clip(mm, 0, 65535).astype(np.uint16)
    ids = scene.seg_lut[geom]  # geom -1 (background) maps to the table's last entry, 0
    return rgb, depth_mm, ids.astype(np.uint16)
