"""The pipeline's range and name checks, run when a pipeline is loaded (``config._check``).

``RANGES`` lists every numeric key with its range (the key named in the error); ``check_names`` makes
sure required topics and frames are named. Kept apart from ``config.py`` (the dataclasses and the
loader) so each stays small; imports nothing of the package but its errors.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from annotator.errors import ConfigError

# zstd's compression levels (what pyarrow accepts: its Codec.minimum/maximum_compression_level).
ZSTD_LEVELS = (-131072, 22)

# Every numeric key's range, checked at load: (section, key, lowest, highest, lowest included, highest
# included); None = unbounded. Camera keys are checked per camera below.
RANGES: tuple[tuple[str, str, float | None, float | None, bool, bool], ...] = (
    ("align", "camera_tolerance_ms", 0.0, None, True, True),
    ("align", "state_max_gap_ms", 0.0, None, True, True),  # 0 = from the joint stream's rate
    ("graph", "min_depth_m", 0.0, None, False, True),
    ("graph", "max_depth_m", 0.0, None, False, True),
    ("graph", "min_score", 0.0, 1.0, True, True),
    ("graph", "nms_iou", 0.0, 1.0, False, True),  # 1 = no suppression
    ("graph", "grasp_radius_m", 0.0, None, True, True),
    ("graph.noise", "box_jitter_px", 0.0, None, True, True),
    ("graph.noise", "miss_rate", 0.0, 1.0, True, True),
    ("graph.noise", "false_positive_rate", 0.0, None, True, True),
    ("cot", "delta_t", 1, None, True, True),
    ("cot", "feasibility_frames", 1, None, True, True),
    ("cot", "gripper_closed_below_m", 0.0, None, False, True),
    ("cot", "gripper_open_above_m", 0.0, None, False, True),
    ("cot", "grasp_max_distance_m", 0.0, None, False, True),
    ("cot.openai", "concurrency", 1, None, True, True),
    ("cot.openai", "max_retries", 1, None, True, True),
    ("cot.openai", "timeout_s", 0.0, None, False, True),
    ("cot.openai", "stride", 1, None, True, True),
    ("cot.openai", "backoff_s", 0.0, None, True, True),
    ("cot.openai", "max_tokens", 1, None, True, True),
    ("episodes", "gap_s", 0.0, None, False, True),
    ("episodes", "min_s", 0.0, None, True, True),
    ("shard", "action_horizon", 0, None, True, True),
    ("shard", "target_shard_mb", 1, None, True, True),
    ("shard", "row_group_rows", 1, None, True, True),
    ("shard", "val_fraction", 0.0, 1.0, True, False),
    ("shard", "zstd_level", *ZSTD_LEVELS, True, True),
)


def _range_text(lo: float | None, hi: float | None, lo_in: bool, hi_in: bool) -> str:
    if hi is None:
        return f"must be {'>=' if lo_in else '>'} {lo}"
    if lo is None:
        return f"must be {'<=' if hi_in else '<'} {hi}"
    return f"must be in {'[' if lo_in else '('}{lo}, {hi}{']' if hi_in else ')'}"


def _in_range(v: float, lo: float | None, hi: float | None, lo_in: bool, hi_in: bool) -> bool:
    ok_lo = lo is None or (v >= lo if lo_in else v > lo)
    ok_hi = hi is None or (v <= hi if hi_in else v < hi)
    return ok_lo and ok_hi


def check_ranges(cfg: Any, source: Path) -> None:
    for section, key, lo, hi, lo_in, hi_in in RANGES:
        obj: Any = cfg
        for part in section.split("."):
            obj = getattr(obj, part)
        v = getattr(obj, key)
        if not _in_range(v, lo, hi, lo_in, hi_in):
            raise ConfigError(f"{source}: [{section}] {key}: {_range_text(lo, hi, lo_in, hi_in)}, got {v}")
    for name, cam in cfg.cameras.items():
        if cam.depth_scale <= 0:
            raise ConfigError(f"{source}: [cameras.{name}] depth_scale: must be > 0, got {cam.depth_scale}")
        if cam.intrinsics:
            if len(cam.intrinsics) != 4:
                raise ConfigError(f"{source}: [cameras.{name}] intrinsics: expected [fx, fy, cx, cy]")
            if cam.intrinsics[0] <= 0 or cam.intrinsics[1] <= 0:
                raise ConfigError(f"{source}: [cameras.{name}] intrinsics: fx and fy must be > 0, got {cam.intrinsics}")


def blank(name: str) -> bool:
    """A topic or frame name that names nothing ("", blanks, a lone "/")."""
    return not name.strip().strip("/")


def check_names(cfg: Any, source: Path) -> None:
    """Required topics and frames are named; optional ones are "" (none) or a real name."""
    required: list[tuple[str, str]] = [("[streams] joint_state", cfg.streams.joint_state),
                                       ("[robot] base_frame", cfg.robot.base_frame)]
    optional: list[tuple[str, str]] = [
        ("[streams] joint_command", cfg.streams.joint_command),
        ("[streams] tf_static", cfg.streams.tf_static),
        ("[streams] metadata", cfg.streams.metadata),
        ("[streams] truth_object_poses", cfg.streams.truth_object_poses),
    ]
    for name, cam in cfg.cameras.items():
        required += [(f"[cameras.{name}] rgb", cam.rgb), (f"[cameras.{name}] frame", cam.frame)]
        optional += [(f"[cameras.{name}] {k}", getattr(cam, k)) for k in ("depth", "info", "segmentation", "truth")]
    for i, j in enumerate(cfg.robot.joints):
        required.append((f"[robot] joints[{i}]", j))
    for i, e in enumerate(cfg.robot.end_effectors):
        required.append((f"[robot] end_effectors[{i}]", e))
    for key, value in required:
        if blank(value):
            raise ConfigError(f"{source}: {key}: must name a topic or frame, got {value!r}")
    for key, value in optional:
        if value and blank(value):
            raise ConfigError(f'{source}: {key}: got {value!r}; write "" for none or a real name')
