"""One episode's CoT: the episode-level analysis and the per-frame records, for either generator.

``analyse`` judges feasibility, finds the grasps and builds the plan once per episode;
``build_record`` makes frame t's record (future parts always from the annotations);
``template_texts`` / ``vlm_texts`` give the language parts (scene description and feedback).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from annotator.config import PipelineConfig
from annotator.cot.inputs import CotInputs
from annotator.cot.motion import (
    Feasibility,
    GraspEvent,
    PlanStep,
    build_plan,
    current_step,
    future_frames,
    grasp_events,
    judge_feasibility,
)
from annotator.cot.record import (
    RECORD_VERSION,
    CotRecord,
    CurrentSubtask,
    FutureEndEffector,
    FutureObject,
    FutureState,
    Step,
    Target,
)
from annotator.cot.template import Phraser, feedback_text, scene_text


@dataclass(frozen=True)
class Analysis:
    feasibility: Feasibility
    events: tuple[GraspEvent, ...]
    plan: tuple[PlanStep, ...]

    def assignments(self) -> dict[str, str]:
        """``{target: arm}`` of the plan."""
        return {s.target: s.arm for s in self.plan}


@dataclass(frozen=True)
class Language:
    """The parts of a frame's record that a generator writes."""

    scene: str
    feedback: str
    generator: str


def analyse(inputs: CotInputs, cfg: PipelineConfig) -> Analysis:
    feas = judge_feasibility(inputs, cfg.cot)
    events = grasp_events(inputs, cfg.cot)
    plan = build_plan(inputs, feas, events, cfg.cot.destination)
    return Analysis(feas, tuple(events), tuple(plan))


def targets_of(cfg: PipelineConfig) -> tuple[Target, ...]:
    return tuple(Target(t.label, tuple(t.attributes)) for t in cfg.cot.targets)


def phraser(cfg: PipelineConfig, episode: str, frame: int) -> Phraser:
    return Phraser(cfg.cot.seed, episode, frame)


def template_language(inputs: CotInputs, cfg: PipelineConfig, an: Analysis, t: int) -> Language:
    ph = phraser(cfg, inputs.episode, t)
    feas = an.feasibility
    return Language(
        scene_text(inputs.frames[t], ph),
        feedback_text(targets_of(cfg), feas.targets_present, feas.targets_missing, cfg.cot.destination, ph),
        "template",
    )


def _opt(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def build_record(inputs: CotInputs, cfg: PipelineConfig, an: Analysis, t: int, lang: Language) -> CotRecord:
    n = inputs.n_frames
    t1, c1, t2, c2 = future_frames(t, cfg.cot.delta_t, n)
    future_objects = []
    for label in an.feasibility.targets_present:
        d = inputs.frames[t1].best(label)
        future_objects.append(FutureObject(label, d.point_base if d else None, d.bbox if d else None))
    ees = tuple(
        FutureEndEffector(arm.name, arm.end_effector, inputs.frames[t2].end_effectors[k])
        for k, arm in enumerate(inputs.arms)
    )
    state = FutureState(inputs.joint_names, tuple(_opt(v) for v in inputs.state[t2]), ees)
    plan = tuple(Step(s.subtask, s.arm, s.target) for s in an.plan)
    cur = current_step(list(an.plan), t)
    current = None if cur is None else CurrentSubtask(cur, plan[cur].subtask, plan[cur].arm, plan[cur].target)
    feas = an.feasibility
    return CotRecord(
        version=RECORD_VERSION,
        episode=inputs.episode,
        frame_index=inputs.frames[t].frame_index,
        instruction=cfg.cot.instruction,
        destination=cfg.cot.destination,
        objects_seen=tuple(inputs.frames[t].labels()),
        scene=lang.scene,
        targets=targets_of(cfg),
        targets_present=feas.targets_present,
        targets_missing=feas.targets_missing,
        feasibility=feas.status,
        feedback=lang.feedback,
        plan=plan,
        current_subtask=current,
        future_frame=t1,
        future_objects=tuple(future_objects),
        future_state_frame=t2,
        future_state=state,
        future_frame_clamped=c1,
        future_state_clamped=c2,
        clamped=c1 or c2,
        generator=lang.generator,
    )


def vlm_keyframes(n_frames: int, stride: int) -> list[int]:
    """The frames whose head image the VLM describes: 0 and every ``stride``-th frame."""
    return list(range(0, n_frames, stride))


def vlm_languages(template: Sequence[Language], stride: int, scenes: dict[int, str | None],
                  feedback: str | None, feedback_needed: bool) -> list[Language]:
    """Per frame: the latest keyframe's VLM scene and the VLM feedback, or the template where one
    of them is missing (malformed answer)."""
    out = []
    for t, tpl in enumerate(template):
        scene = scenes.get((t // stride) * stride)
        fb = feedback if feedback_needed else tpl.feedback
        if scene is None or fb is None:
            out.append(tpl)
        else:
            out.append(Language(scene, fb, "openai"))
    return out
