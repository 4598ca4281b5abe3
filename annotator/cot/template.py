"""The offline template generator: simple sentences grounded only in the annotations.

Each section has several phrasings; which one a frame gets is chosen by a stable hash of
([cot] seed, episode, frame, section) — SHA-256, never Python's salted ``hash()`` — so reruns are
byte-identical while the language of an episode is not one fixed string.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass

from annotator.cot.inputs import FrameView
from annotator.cot.record import CurrentSubtask, Step, Target

# |y| below this (metres) is "in the middle" of the robot's workspace.
_MIDDLE_M = 0.05


def stable_int(*parts: object) -> int:
    """A 64-bit integer from the parts' text, identical on every run and machine."""
    text = "\x1f".join(str(p) for p in parts)
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "big")


@dataclass(frozen=True)
class Phraser:
    seed: int
    episode: str
    frame: int

    def choose(self, section: str, options: Sequence[str]) -> str:
        return options[stable_int(self.seed, self.episode, self.frame, section) % len(options)]


def is_plural(label: str) -> bool:
    return label.endswith("s") and not label.endswith("ss")


def a(label: str) -> str:
    """'a fish', 'an egg', 'some shorts'."""
    if is_plural(label):
        return f"some {label}"
    return f"{'an' if label[:1].lower() in 'aeiou' else 'a'} {label}"


def be(label: str) -> str:
    return "are" if is_plural(label) else "is"


def join(items: Sequence[str]) -> str:
    items = list(items)
    if not items:
        return ""
    if len(items) == 1:
        return items[0]
    return ", ".join(items[:-1]) + " and " + items[-1]


def side_phrase(y: float) -> str:
    if y > _MIDDLE_M:
        return "on the left"
    if y < -_MIDDLE_M:
        return "on the right"
    return "in the middle"


def scene_text(frame: FrameView, ph: Phraser) -> str:
    """One simple sentence per detected object (label and side), or a sentence saying none is seen."""
    labels = frame.labels()
    if not labels:
        return ph.choose("scene.none", ("I see no objects.", "The scene looks empty to me.", "No object is visible."))
    sentences = [ph.choose("scene.intro", ("I see {}.", "In front of me there {} {}.", "The scene has {}."))]
    first = sentences[0]
    names = join([a(x) for x in labels])
    sentences[0] = first.format(be(labels[0]), names) if first.count("{}") == 2 else first.format(names)
    for label in labels:
        d = frame.best(label)
        if d is None or d.point_base is None:
            continue
        where = side_phrase(d.point_base[1])
        s = ph.choose(f"scene.{label}", ("The {l} {b} {w}.", "{W}, there {b} {al}.", "{Al} {b} {w}."))
        sentences.append(s.format(l=label, b=be(label), w=where, W=where[0].upper() + where[1:],
                                  al=a(label), Al=a(label)[0].upper() + a(label)[1:]))
    return " ".join(sentences)


def _target_reason(t: Target) -> str:
    return join(list(t.attributes)) if t.attributes else "needed"


def task_text(instruction: str, targets: Sequence[Target], present: Sequence[str], missing: Sequence[str],
              ph: Phraser) -> str:
    """Instruction interpretation: what each target stands for, which are here and which are not."""
    intro = ph.choose("task.intro", ('The instruction: "{}"', 'I am asked: "{}"', 'The user says: "{}"'))
    parts = [intro.format(instruction.strip())]
    for t in targets:
        s = ph.choose(f"task.{t.label}", ("The {l} would do: {r}.", "{Al} {f}: {r}.", "I need {al} ({r})."))
        parts.append(s.format(l=t.label, r=_target_reason(t), al=a(t.label), f="fit" if is_plural(t.label) else "fits",
                              Al=a(t.label)[0].upper() + a(t.label)[1:]))
    parts.append(f"Present: {', '.join(present) or 'none'}. Missing: {', '.join(missing) or 'none'}.")
    return " ".join(parts)


def feedback_text(targets: Sequence[Target], present: Sequence[str], missing: Sequence[str], destination: str,
                  ph: Phraser) -> str:
    """The paper's feedback: what is missing and a suggestion; no grasp when nothing satisfies it."""
    reasons = {t.label: _target_reason(t) for t in targets}
    if not missing:
        return ph.choose("feedback.full", (
            "Everything needed is here, so the task can be done.",
            "All the needed items are here; the task is feasible.",
            "The scene satisfies the instruction.",
        ))
    wants = join([f"{a(m)} ({reasons[m]})" for m in missing])
    missing_s = ph.choose("feedback.missing", ("{} {} missing from the scene.", "I cannot find {} here.",
                                               "There is no {} here."))
    if missing_s.count("{}") == 2:
        what = missing_s.format(join([f"The {m}" if i == 0 else f"the {m}" for i, m in enumerate(missing)]),
                                "are" if len(missing) > 1 or is_plural(missing[0]) else "is")
    else:
        what = missing_s.format(join(list(missing)))
    suggest = ph.choose("feedback.suggest", ("Please add {}.", "You could bring {}.", "I suggest adding {}."))
    parts = [what, suggest.format(wants)]
    if present:
        doing = ph.choose("feedback.partial", ("I will put {} on the {}.", "I can still move {} to the {}.",
                                               "For now I place {} on the {}."))
        parts.append(doing.format(join([f"the {p}" for p in present]), destination))
    else:
        parts.append(ph.choose("feedback.none", ("Nothing here satisfies the instruction, so no grasp is planned.",
                                                 "The task cannot be done with these items; I plan no grasp.",
                                                 "No item fits the instruction, so I will not grasp anything.")))
    return " ".join(parts)


def step_text(step: Step | CurrentSubtask, destination: str) -> str:
    """A step in one fixed wording (the plan and the current subtask refer to the same step)."""
    if step.subtask == "pick":
        return f"pick up the {step.target} with the {step.arm} arm"
    return f"bring the {step.target} to the {destination} with the {step.arm} arm"


def plan_text(plan: Sequence[Step], destination: str, ph: Phraser) -> str:
    if not plan:
        return ph.choose("plan.none", ("No grasp is planned.", "There is nothing to grasp.",
                                       "No subtask: nothing fits the instruction."))
    arms = list(dict.fromkeys(s.arm for s in plan))
    intro = ph.choose("plan.intro", ("I will use {}.", "The plan uses {}.", "This needs {}."))
    arm_s = "both arms" if len(arms) > 1 else f"the {arms[0]} arm"
    steps = " ".join(f"{i + 1}) {step_text(s, destination)}." for i, s in enumerate(plan))
    return f"{intro.format(arm_s)} {steps}"


def subtask_text(current: CurrentSubtask | None, n_steps: int, destination: str, ph: Phraser) -> str:
    if n_steps == 0:
        return ph.choose("subtask.none", ("None, no grasp is planned.", "Nothing to do.", "No subtask."))
    if current is None:
        return ph.choose("subtask.done", ("All subtasks are done.", "The task is complete.",
                                          "Every subtask is finished."))
    return f"{current.index + 1} of {n_steps}: {step_text(current, destination)}."
