"""Pipeline configuration: one TOML file per robot-and-task setup, loaded into frozen dataclasses.

Loading is strict: an unknown key, a wrong type or a missing required key is a ``ConfigError`` that
names the file and the key (``pipelines/x.toml: [align] state: expected one of ...``). Defaults live
here and nowhere else. Every key is documented in ``pipelines/README.md``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Union, get_args, get_origin, get_type_hints

from annotator.config_checks import blank as _blank
from annotator.config_checks import check_names as _check_names
from annotator.config_checks import check_ranges as _check_ranges
from annotator.errors import ConfigError

ClockName = Literal["header", "log"]
StateMode = Literal["interpolate", "previous", "nearest"]
DetectorName = Literal["sim", "yolo-world", "precomputed"]
DepthMode = Literal["center", "median", "centroid", "plane"]
PlaneShape = Literal["cylinder", "ellipsoid"]
TemporalMode = Literal["causal", "none"]
GeneratorName = Literal["template", "openai"]
SplitMode = Literal["none", "topic", "gap"]


@dataclass(frozen=True)
class GripperConfig:
    # The gripper's driven joint (one of [robot] joints), e.g. "left_drive_joint".
    joint: str
    # Its value when fully open and when fully closed, in the joint's units (either direction: the
    # xArm gripper's drive_joint is 0 open, 0.85 closed; a Panda finger 0.04 open, 0 closed).
    open: float
    closed: float
    # The two finger (pad) links whose distance is the opening, one per side; () = found from the URDF
    # (the links that hang from the hand and move with the gripper's joints, when there are two).
    finger_links: tuple[str, ...] = ()


@dataclass(frozen=True)
class RobotConfig:
    # URDF path; relative paths are resolved against the TOML file's folder.
    urdf: Path
    # The robot base frame (REP-103: x forward, z up); every 3D output is expressed in it.
    base_frame: str
    # URDF joint names in the order of the state/action vector.
    joints: tuple[str, ...]
    # End-effector link names (one per arm), nodes of the Pose-Object Graph.
    end_effectors: tuple[str, ...]
    # A display name; defaults to the URDF's robot name.
    name: str = ""
    # Joints whose chain origins become graph nodes; defaults to every arm joint in `joints`.
    graph_joints: tuple[str, ...] = ()
    # One gripper per end effector (same order), for grippers the URDF alone does not describe (which
    # way closes, which links are the fingers); () = inferred (the fingers' joint closes towards its
    # lower limit, two finger links).
    grippers: tuple[GripperConfig, ...] = ()


@dataclass(frozen=True)
class CameraConfig:
    # Topic of the colour image (sensor_msgs/CompressedImage or sensor_msgs/Image).
    rgb: str
    # The camera's optical frame (z forward, x right, y down); resolved through /tf_static and FK.
    frame: str
    # Topic of the depth image (sensor_msgs/Image 16UC1/32FC1 or CompressedImage PNG); "" if none.
    depth: str = ""
    # Topic of sensor_msgs/CameraInfo; "" if the intrinsics are given below.
    info: str = ""
    # Metres per depth unit (0.001 for 16UC1 millimetres; 32FC1 depth is already metres).
    depth_scale: float = 0.001
    # Intrinsics [fx, fy, cx, cy] used when the log has no CameraInfo.
    intrinsics: tuple[float, ...] = ()
    # Simulator-only: instance segmentation topic (sensor_msgs/Image), "" for real robots.
    segmentation: str = ""
    # Simulator-only: topic with the true capture instant and joint vector of each render.
    truth: str = ""
    # Topic of the depth stream's own sensor_msgs/CameraInfo, where depth is not registered to colour
    # (RealSense: depth fx 388 vs colour fx 604); "" = depth shares the colour image's intrinsics and size.
    depth_info: str = ""
    # The depth image's optical frame where it differs from `frame` (resolved like `frame`); "" = `frame`.
    depth_frame: str = ""


@dataclass(frozen=True)
class StreamsConfig:
    # sensor_msgs/JointState of the measured joints (the observation.state source).
    joint_state: str
    # sensor_msgs/JointState of the commanded joint targets (the action source); "" if none.
    joint_command: str = ""
    # tf2_msgs/TFMessage (or legacy tf/tfMessage) with the fixed camera mounts.
    tf_static: str = "/tf_static"
    # Which timestamp is the truth: "header" (message header stamp) or "log" (recorder log time).
    clock: ClockName = "header"
    # std_msgs/String topic with the episode metadata as JSON (our simulator writes it); "" if none.
    metadata: str = "/episode_metadata"
    # Simulator-only: geometry_msgs/PoseArray with the true object poses at every head render.
    truth_object_poses: str = ""


@dataclass(frozen=True)
class AlignConfig:
    # The reference camera whose stamps define one output row per frame.
    reference: str = "head"
    # Max |Δt| for pairing another camera's frame; 0 means half the reference camera's period.
    camera_tolerance_ms: float = 0.0
    # How joint states are sampled at a frame stamp.
    state: StateMode = "interpolate"
    # The largest gap between the two bracketing joint samples that may be used (and the longest a
    # command stays in effect); 0 means STATE_GAP_PERIODS (3) times the stream's median period.
    state_max_gap_ms: float = 0.0


@dataclass(frozen=True)
class DetectorNoiseConfig:
    # Gaussian jitter (pixels, std) added to each box edge by the `sim` detector.
    box_jitter_px: float = 0.0
    # Probability that the `sim` detector misses an object in a frame.
    miss_rate: float = 0.0
    # Expected number of false-positive boxes per frame (mask-less, random place and label).
    false_positive_rate: float = 0.0
    # The false boxes' scores are drawn uniformly in [low, high].
    false_positive_scores: tuple[float, ...] = (0.3, 0.7)
    # Seed of the noise model (combined with the episode and frame for determinism).
    seed: int = 0
    # Whether the `sim` detector passes instance masks on (false: boxes only, like YOLO-World).
    masks: bool = True


@dataclass(frozen=True)
class GraphConfig:
    # Detector back-end: "sim" (segmentation topic), "yolo-world" or "precomputed" (JSON Lines).
    detector: DetectorName = "sim"
    # Object classes to detect (YOLO-World prompts; labels kept by the other detectors).
    classes: tuple[str, ...] = ()
    # How a detection's depth becomes a 3D point: "center", "median" or "centroid"; "plane" for a camera
    # without depth: the detection's box on the known support surface `support_z_m`.
    depth: DepthMode = "centroid"
    # `plane` mode: height (m) of the horizontal surface the objects rest on, in [robot] base_frame.
    support_z_m: float | None = None
    # `plane` mode: the shape each object is fitted as to its box: "cylinder" (upright: cups, boxes, plates)
    # or "ellipsoid" (of revolution: fruit, balls).
    plane_shape: PlaneShape = "cylinder"
    # Valid depth range in metres; depth outside it is invalid (the node is kept, flagged).
    min_depth_m: float = 0.1
    max_depth_m: float = 5.0
    # The camera whose detections become object nodes.
    camera: str = "head"
    # Minimum detection score kept.
    min_score: float = 0.0
    # Per-class minimum scores (label -> score); a label not listed uses min_score.
    min_scores: dict[str, float] = field(default_factory=dict)
    # Of boxes of one label overlapping by IoU above this, the best-scored stays; 1: keep duplicates.
    nms_iou: float = 0.5
    # "causal": object nodes fused over time per track, from that frame and earlier ones
    # (perception/tracking.py); "none": every frame on its own.
    temporal: TemporalMode = "causal"
    # `precomputed`: the JSON Lines file (relative to the TOML file).
    detections_file: str = ""
    # `yolo-world`: the local weights file (nothing is downloaded).
    weights: str = ""
    # `sim`: the noise model.
    noise: DetectorNoiseConfig = field(default_factory=DetectorNoiseConfig)
    # `centroid` mode: an object between the fingers of a closing gripper whose visible points come
    # within this distance (m) of its end effector is held: its node goes to the end effector. 0: off (also
    # the `plane` mode's held rule, perception.plane.held_in_image).
    grasp_radius_m: float = 0.05


@dataclass(frozen=True)
class TargetConfig:
    # Object label, as the detector reports it.
    label: str
    # Why it satisfies the instruction, e.g. ["river food"] or ["spicy"].
    attributes: tuple[str, ...] = ()


@dataclass(frozen=True)
class OpenAIConfig:
    # Base URL of an OpenAI-compatible server, e.g. http://127.0.0.1:8000/v1.
    base_url: str = "http://127.0.0.1:8000/v1"
    # Model name served there, e.g. Qwen/Qwen2.5-VL-7B-Instruct.
    model: str = "Qwen/Qwen2.5-VL-7B-Instruct"
    # Name of the environment variable that holds the API key ("" for none).
    api_key_env: str = "OPENAI_API_KEY"
    # Requests in flight at once.
    concurrency: int = 4
    # Attempts per request (with exponential backoff); a server still unreachable (or answering
    # HTTP errors) after them stops the stage with a GeneratorError. A malformed answer falls back
    # to the template for that frame instead.
    max_retries: int = 3
    # Seconds per request.
    timeout_s: float = 60.0
    # Which frames get a VLM description: every `stride`-th frame (others reuse the latest).
    stride: int = 30
    # First backoff in seconds between attempts (doubled after each failed attempt).
    backoff_s: float = 1.0
    # Most tokens per answer.
    max_tokens: int = 256
    # The scene prompt (the paper's first prompt); {destination} and {instruction} are filled in.
    scene_prompt: str = (
        "The desk contains the necessary items and a {destination}. Please observe the image and "
        "describe the items on the desk with very simple sentences."
    )
    # The feedback prompt (the paper's second), sent only when a target is missing.
    feedback_prompt: str = (
        "{instruction} Please recommend the items that are still missing from the table and needed "
        "with very simple sentences."
    )


@dataclass(frozen=True)
class CotConfig:
    # The (ambiguous) instruction given to the robot.
    instruction: str = ""
    # Future-frame interval Δt in frames (t' = floor(t/Δt)·Δt + Δt, t'' = t + Δt).
    delta_t: int = 30
    # "template" (offline, deterministic) or "openai" (an OpenAI-compatible VLM server).
    generator: GeneratorName = "template"
    # The task knowledge: which objects satisfy the instruction, and why.
    targets: tuple[TargetConfig, ...] = ()
    # Seed for the choice of phrasings.
    seed: int = 0
    # Frames at the episode start over which feasibility is judged.
    feasibility_frames: int = 10
    # A short name of the goal place, used in the plan ("plate", "basket").
    destination: str = "plate"
    # Arm names, one per [robot] end_effectors entry; default: each end effector's name up to its
    # first "_" ("left_tcp" -> "left").
    arms: tuple[str, ...] = ()
    # Gripper joints in [robot] joints, one per end effector; default: the joint that starts with
    # the arm's name and contains "finger" or "gripper".
    gripper_joints: tuple[str, ...] = ()
    # A gripper counts as closed once its joint drops below this (metres; the Panda finger is 0.04
    # open and stops at half the object's width, 0.033 on the simulator's shorts) ...
    gripper_closed_below_m: float = 0.036
    # ... and as open again once it rises above this (hysteresis; must be >= the closed level).
    gripper_open_above_m: float = 0.038
    # A closing gripper grasps the nearest object within this distance of its end effector.
    grasp_max_distance_m: float = 0.15
    openai: OpenAIConfig = field(default_factory=OpenAIConfig)


@dataclass(frozen=True)
class EpisodesConfig:
    # How a log becomes episodes: "none" (the log is one episode), "topic" (an episode starts at each
    # message of `topic`), "gap" (an episode ends where the reference camera is silent over `gap_s`).
    split: SplitMode = "none"
    # split = "topic": the marker topic (any message type); each message's log time starts an episode.
    topic: str = ""
    # split = "gap": a silence (log time) of the [align] reference camera's rgb topic longer than this
    # ends an episode.
    gap_s: float = 2.0
    # Pieces of a split log shorter than this (log time) are not episodes.
    min_s: float = 1.0


@dataclass(frozen=True)
class ShardConfig:
    # Action chunk length H; 0 means `[cot] delta_t`.
    action_horizon: int = 0
    # Target size of one Parquet shard file in megabytes.
    target_shard_mb: int = 256
    # Rows per Parquet row group (a streaming reader holds one at a time).
    row_group_rows: int = 64
    # Fraction of episodes held out for validation (chosen deterministically by episode).
    val_fraction: float = 0.1
    # zstd level of the Parquet files.
    zstd_level: int = 3


@dataclass(frozen=True)
class PipelineConfig:
    robot: RobotConfig
    cameras: dict[str, CameraConfig]
    streams: StreamsConfig
    align: AlignConfig = field(default_factory=AlignConfig)
    graph: GraphConfig = field(default_factory=GraphConfig)
    cot: CotConfig = field(default_factory=CotConfig)
    shard: ShardConfig = field(default_factory=ShardConfig)
    episodes: EpisodesConfig = field(default_factory=EpisodesConfig)
    # A free-form name of this setup.
    name: str = ""
    # Where the TOML was read from (not a key in the file).
    source: Path = Path()

    @property
    def action_horizon(self) -> int:
        return self.shard.action_horizon or self.cot.delta_t

    @property
    def base_dir(self) -> Path:
        return self.source.parent

    def resolve(self, relative: str | Path) -> Path:
        """Resolve a path written in the TOML relative to the TOML's folder."""
        p = Path(relative)
        return p if p.is_absolute() else (self.base_dir / p).resolve()

    def to_dict(self) -> dict[str, Any]:
        """The configuration as plain JSON-able data (paths as strings, the source left out)."""
        d = _to_plain(self)
        d.pop("source", None)
        d["robot"]["urdf"] = str(self.robot.urdf)
        return d

    def hash(self) -> str:
        """A stable hash of the configuration (and of the URDF's bytes)."""
        payload = json.dumps(self.to_dict(), sort_keys=True).encode()
        h = hashlib.sha256(payload)
        if self.robot.urdf.is_file():
            h.update(self.robot.urdf.read_bytes())
        return h.hexdigest()[:16]

    def section_hash(self, *sections: str) -> str:
        """Hash of selected sections: a stage's completion marker depends only on what it reads."""
        d = self.to_dict()
        payload = json.dumps({s: d[s] for s in sections}, sort_keys=True).encode()
        h = hashlib.sha256(payload)
        if "robot" in sections and self.robot.urdf.is_file():
            h.update(self.robot.urdf.read_bytes())
        return h.hexdigest()[:16]


def _to_plain(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {k: _to_plain(v) for k, v in obj.items()}
    if isinstance(obj, tuple | list):
        return [_to_plain(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    return obj


# ---------------------------------------------------------------------------------------- loading


def load_pipeline(path: str | Path) -> PipelineConfig:
    """Read and check a pipeline TOML file."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: pipeline file not found")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ConfigError(f"{path}: not valid TOML: {err}") from err
    return pipeline_from_dict(data, path)


def pipeline_from_dict(data: dict[str, Any], source: Path) -> PipelineConfig:
    """Build a ``PipelineConfig`` from parsed TOML, naming the file and key on any mistake."""
    source = Path(source).resolve()
    data = dict(data)
    data.pop("source", None)
    cfg = _build(PipelineConfig, data, source, [])
    cfg = dataclasses.replace(cfg, source=source)
    urdf = cfg.resolve(cfg.robot.urdf)
    cfg = dataclasses.replace(cfg, robot=dataclasses.replace(cfg.robot, urdf=urdf))
    _check(cfg, source)
    return cfg


def _where(path: list[str]) -> str:
    if not path:
        return "top level"
    if len(path) == 1:
        return f"[{path[0]}]"
    return f"[{'.'.join(path[:-1])}] {path[-1]}"


def _build(cls: type, data: Any, source: Path, path: list[str]) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: {_where(path)}: expected a table, got {type(data).__name__}")
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.name != "source"}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        key = unknown[0]
        import difflib

        close = difflib.get_close_matches(key, list(fields), n=1)
        hint = f" (did you mean '{close[0]}'?)" if close else f" (known keys: {', '.join(sorted(fields))})"
        raise ConfigError(f"{source}: {_where([*path, key])}: unknown key{hint}")
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        if name not in data:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise ConfigError(f"{source}: {_where([*path, name])}: required key is missing")
            continue
        kwargs[name] = _convert(hints[name], data[name], source, [*path, name])
    return cls(**kwargs)


def _type_name(tp: Any) -> str:
    if get_origin(tp) is Literal:
        return "one of " + ", ".join(repr(a) for a in get_args(tp))
    return getattr(tp, "__name__", str(tp))


def _convert(tp: Any, value: Any, source: Path, path: list[str]) -> Any:
    origin = get_origin(tp)
    where = f"{source}: {_where(path)}"
    if origin is Literal:
        if value not in get_args(tp):
            raise ConfigError(f"{where}: expected {_type_name(tp)}, got {value!r}")
        return value
    if origin in (Union, types.UnionType):
        given = [a for a in get_args(tp) if a is not type(None)]
        if len(given) == 1:  # an optional key (None = not given): the value's own error
            return _convert(given[0], value, source, path)
        for arg in get_args(tp):
            try:
                return _convert(arg, value, source, path)
            except ConfigError:
                continue
        raise ConfigError(f"{where}: {value!r} has the wrong type")
    if origin is tuple:
        if not isinstance(value, list):
            raise ConfigError(f"{where}: expected a list, got {type(value).__name__}")
        (item_tp, _ellipsis) = get_args(tp)
        return tuple(_convert(item_tp, v, source, [*path[:-1], f"{path[-1]}[{i}]"]) for i, v in enumerate(value))
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table, got {type(value).__name__}")
        _key_tp, val_tp = get_args(tp)
        return {k: _convert(val_tp, v, source, [*path, k]) for k, v in value.items()}
    if dataclasses.is_dataclass(tp):
        return _build(typing.cast(type, tp), value, source, path)
    if tp is Path:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a path string, got {type(value).__name__}")
        return Path(value)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{where}: expected a finite number, got {value!r}; write a real value")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{where}: unsupported type {tp}")  # pragma: no cover - a bug in this module


def _check(cfg: PipelineConfig, source: Path) -> None:
    """Checks that span keys."""
    if not cfg.cameras:
        raise ConfigError(f"{source}: [cameras]: at least one camera is required")
    if cfg.align.reference not in cfg.cameras:
        raise ConfigError(
            f"{source}: [align] reference: camera '{cfg.align.reference}' is not one of "
            f"[cameras.*] ({', '.join(cfg.cameras)})"
        )
    if cfg.graph.camera not in cfg.cameras:
        raise ConfigError(f"{source}: [graph] camera: '{cfg.graph.camera}' is not a configured camera")
    if not cfg.robot.joints:
        raise ConfigError(f"{source}: [robot] joints: the joint list is empty")
    if len(set(cfg.robot.joints)) != len(cfg.robot.joints):
        raise ConfigError(f"{source}: [robot] joints: a joint is listed twice")
    _check_ranges(cfg, source)
    _check_names(cfg, source)
    ep = cfg.episodes
    if ep.split == "topic" and _blank(ep.topic):
        raise ConfigError(f'{source}: [episodes] topic: split = "topic" needs the marker topic')
    if cfg.cot.gripper_closed_below_m > cfg.cot.gripper_open_above_m:
        raise ConfigError(
            f"{source}: [cot] gripper_closed_below_m/gripper_open_above_m: need closed <= open, got "
            f"{cfg.cot.gripper_closed_below_m} > {cfg.cot.gripper_open_above_m}"
        )
    if cfg.graph.min_depth_m >= cfg.graph.max_depth_m:
        raise ConfigError(f"{source}: [graph] min_depth_m/max_depth_m: need min < max")
    _check_graph_depth(cfg, source)
    _check_grippers(cfg, source)
    _check_graph(cfg, source)
    if cfg.graph.detector == "precomputed" and not cfg.graph.detections_file:
        raise ConfigError(f"{source}: [graph] detections_file: required when detector = 'precomputed'")
    if not cfg.robot.urdf.is_file():
        raise ConfigError(f"{source}: [robot] urdf: file not found: {cfg.robot.urdf}")
    from annotator.kinematics import check_robot_names

    check_robot_names(cfg.robot, source)


def _check_graph_depth(cfg: PipelineConfig, source: Path) -> None:
    """A depth mode needs the [graph] camera's depth; ``plane`` needs the support surface."""
    g = cfg.graph
    cam = cfg.cameras[g.camera]
    for name, c in cfg.cameras.items():
        for key in ("depth_info", "depth_frame"):
            if getattr(c, key) and not c.depth:
                raise ConfigError(f"{source}: [cameras.{name}] {key}: the camera has no depth topic (depth is empty)")
    if g.depth == "plane":
        if g.support_z_m is None:
            raise ConfigError(
                f'{source}: [graph] support_z_m: depth = "plane" needs the height (m) of the surface the objects '
                f"rest on, in [robot] base_frame ({cfg.robot.base_frame}), e.g. the table top"
            )
        if not math.isfinite(g.support_z_m):
            raise ConfigError(f"{source}: [graph] support_z_m: must be a finite height in metres")
    elif not cam.depth:
        raise ConfigError(
            f"{source}: [graph] depth: mode '{g.depth}' needs a depth image but camera '{g.camera}' has none "
            f'([cameras.{g.camera}] depth is empty); for an RGB-only camera set [graph] depth = "plane" and '
            f"support_z_m, or configure [cameras.{g.camera}] depth"
        )


def _check_grippers(cfg: PipelineConfig, source: Path) -> None:
    grippers = cfg.robot.grippers
    if not grippers:
        return
    ees = cfg.robot.end_effectors
    if len(grippers) != len(ees):
        raise ConfigError(
            f"{source}: [robot] grippers: need one per [robot] end_effectors entry ({', '.join(ees)}), "
            f"got {len(grippers)}"
        )
    for i, gr in enumerate(grippers):
        where = f"{source}: [robot] grippers[{i}]"
        if gr.joint not in cfg.robot.joints:
            raise ConfigError(f"{where} joint: '{gr.joint}' is not in [robot] joints")
        if not (math.isfinite(gr.open) and math.isfinite(gr.closed)) or gr.open == gr.closed:
            raise ConfigError(f"{where} open/closed: need two different finite joint values, got "
                              f"{gr.open} and {gr.closed}")
        if gr.finger_links and (len(gr.finger_links) != 2 or gr.finger_links[0] == gr.finger_links[1]):
            raise ConfigError(f"{where} finger_links: need two links (one finger pad per side), got "
                              f"{list(gr.finger_links)}")
    if cfg.cot.gripper_joints and tuple(cfg.cot.gripper_joints) != tuple(g.joint for g in grippers):
        raise ConfigError(f"{source}: [cot] gripper_joints: disagrees with [robot] grippers' joints; keep one of them")
def _check_graph(cfg: PipelineConfig, source: Path) -> None:
    """[graph] scores, NMS and [graph.noise]: finite numbers in their ranges (a NaN fails every test)."""
    g, n = cfg.graph, cfg.graph.noise

    def unit(value: float, key: str) -> None:
        if not (0.0 <= value <= 1.0):
            raise ConfigError(f"{source}: {key}: must be a number in [0, 1], got {value}")

    unit(g.min_score, "[graph] min_score")
    for label, score in g.min_scores.items():
        unit(score, f"[graph.min_scores] {label}")
        if g.classes and label not in g.classes:
            raise ConfigError(f"{source}: [graph.min_scores] {label}: not one of [graph] classes "
                              f"({', '.join(g.classes)})")
    if not (0.0 < g.nms_iou <= 1.0):
        raise ConfigError(f"{source}: [graph] nms_iou: must be in (0, 1] (1: no suppression), got {g.nms_iou}")
    if not (0.0 <= n.box_jitter_px < 1e6):
        raise ConfigError(f"{source}: [graph.noise] box_jitter_px: must be >= 0 pixels, got {n.box_jitter_px}")
    unit(n.miss_rate, "[graph.noise] miss_rate")
    if not (0.0 <= n.false_positive_rate <= 1000.0):
        raise ConfigError(f"{source}: [graph.noise] false_positive_rate: must be a number of boxes per frame "
                          f">= 0, got {n.false_positive_rate}")
    lo_hi = n.false_positive_scores
    if len(lo_hi) != 2 or not (0.0 <= lo_hi[0] <= lo_hi[1] <= 1.0):
        raise ConfigError(f"{source}: [graph.noise] false_positive_scores: expected [low, high] with "
                          f"0 <= low <= high <= 1, got {list(lo_hi)}")
