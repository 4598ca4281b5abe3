"""The structured CoT record of one frame (schema ``schemas/cot_record.json``).

The record is the truth; the text is rendered from it (``render``). It is stored as a compact JSON
string with sorted keys (``to_json``) beside the text in cot/cot.parquet.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, fields, is_dataclass
from typing import Any

RECORD_VERSION = 1


@dataclass(frozen=True)
class Target:
    label: str
    attributes: tuple[str, ...]


@dataclass(frozen=True)
class Step:
    subtask: str  # "pick" | "place"
    arm: str
    target: str


@dataclass(frozen=True)
class CurrentSubtask:
    # Index into ``plan``.
    index: int
    subtask: str
    arm: str
    target: str


@dataclass(frozen=True)
class FutureObject:
    label: str
    # The graph stage's detection of the target at t' (highest score): base-frame point and xyxy box;
    # None when the target is not detected there (e.g. held out of view), or its depth was invalid.
    position: tuple[float, float, float] | None
    bbox: tuple[float, float, float, float] | None


@dataclass(frozen=True)
class FutureEndEffector:
    arm: str
    name: str
    position: tuple[float, float, float] | None


@dataclass(frozen=True)
class FutureState:
    # Joint state at t'' in [robot] joints order (None where the frame table has no state).
    joint_names: tuple[str, ...]
    joints: tuple[float | None, ...]
    end_effectors: tuple[FutureEndEffector, ...]


@dataclass(frozen=True)
class CotRecord:
    version: int
    episode: str
    frame_index: int
    instruction: str
    destination: str
    # Scene understanding: labels detected at this frame (detection order, each once) and its sentences.
    objects_seen: tuple[str, ...]
    scene: str
    # Instruction interpretation and feasibility, judged over the episode's first frames.
    targets: tuple[Target, ...]
    targets_present: tuple[str, ...]
    targets_missing: tuple[str, ...]
    feasibility: str  # "full" | "partial" | "none"
    feedback: str
    # The subtask plan and the step in progress (None once every step is done, or with no plan).
    plan: tuple[Step, ...]
    current_subtask: CurrentSubtask | None
    # Imagination: target objects at t' and the robot state at t''.
    future_frame: int
    future_objects: tuple[FutureObject, ...]
    future_state_frame: int
    future_state: FutureState
    # t' (resp. t'') lay beyond the last frame and was clamped to it; ``clamped`` is either.
    future_frame_clamped: bool
    future_state_clamped: bool
    clamped: bool
    generator: str  # "template" | "openai"

    def to_dict(self) -> dict[str, Any]:
        return _plain(self)  # type: ignore[no-any-return]

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"), allow_nan=False, ensure_ascii=False)


def _plain(obj: Any) -> Any:
    """Dataclasses -> dicts, tuples -> lists (``dataclasses.asdict`` without its deep copies)."""
    tp = type(obj)
    if tp in _SCALARS:
        return obj
    if tp is tuple or tp is list:
        return [v if type(v) in _SCALARS else _plain(v) for v in obj]
    if is_dataclass(obj):
        return {f.name: _plain(getattr(obj, f.name)) for f in fields(obj)}
    return obj


_SCALARS = frozenset({str, int, float, bool, type(None)})
