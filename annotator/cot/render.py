"""The record rendered as text: tagged sections in a fixed order, numbers with a fixed precision.

```
SCENE: <sentences>
TASK: <instruction interpretation; Present: ... Missing: ...>
FEEDBACK: <feedback>
PLAN: <n) step. ...>
SUBTASK: <k of n: step.>
FUTURE OBJECTS: frame <t'>: <label> at (x, y, z) m, box (x1, y1, x2, y2) px; ... [clamped]
FUTURE STATE: frame <t''>: <arm> arm joints (q1, ..., q7) rad, gripper g m, end effector (x, y, z) m; ... [clamped]
```
One section per line; lengths in metres with 3 decimals, angles in radians with 3 decimals, boxes in
whole pixels. A section's own text never contains a newline.
"""

from __future__ import annotations

from collections.abc import Sequence

from annotator.cot.inputs import Arm
from annotator.cot.record import CotRecord
from annotator.cot.template import Phraser, plan_text, subtask_text, task_text

TAGS = ("SCENE:", "TASK:", "FEEDBACK:", "PLAN:", "SUBTASK:", "FUTURE OBJECTS:", "FUTURE STATE:")
CLAMPED = "[clamped to the last frame]"


def num(value: float, digits: int = 3) -> str:
    """Fixed precision, never '-0.000'."""
    s = f"{value:.{digits}f}"
    return s[1:] if s[0] == "-" and not s.strip("-0.") else s


def vec(values: Sequence[float], digits: int = 3) -> str:
    return "(" + ", ".join(num(v, digits) for v in values) + ")"


def one_line(text: str) -> str:
    return " ".join(text.split())


def future_objects_text(rec: CotRecord) -> str:
    if not rec.future_objects:
        body = "no target objects."
    else:
        parts = []
        for o in rec.future_objects:
            if o.position is None and o.bbox is None:
                parts.append(f"{o.label} not visible")
                continue
            where = f"at {vec(o.position)} m" if o.position is not None else "at unknown depth"
            box = f", box {vec(o.bbox, 0)} px" if o.bbox is not None else ""
            parts.append(f"{o.label} {where}{box}")
        body = "; ".join(parts) + "."
    tail = f" {CLAMPED}" if rec.future_frame_clamped else ""
    return f"frame {rec.future_frame}: {body}{tail}"


def future_state_text(rec: CotRecord, arms: Sequence[Arm]) -> str:
    st = rec.future_state
    parts = []
    for arm, ee in zip(arms, st.end_effectors, strict=True):
        q = [st.joints[i] for i in arm.joint_indices]
        g = st.joints[arm.gripper_index]
        joints = vec([v for v in q if v is not None]) if all(v is not None for v in q) else "unknown"
        grip = num(g) if g is not None else "unknown"
        pos = vec(ee.position) if ee.position is not None else "unknown"
        parts.append(f"{arm.name} arm joints {joints} rad, gripper {grip} m, end effector {pos} m")
    tail = f" {CLAMPED}" if rec.future_state_clamped else ""
    return f"frame {rec.future_state_frame}: " + "; ".join(parts) + "." + tail


def render_text(rec: CotRecord, arms: Sequence[Arm], ph: Phraser) -> str:
    """The tagged text of one record."""
    targets = rec.targets
    sections = (
        one_line(rec.scene),
        one_line(task_text(rec.instruction, targets, rec.targets_present, rec.targets_missing, ph)),
        one_line(rec.feedback),
        plan_text(rec.plan, rec.destination, ph),
        subtask_text(rec.current_subtask, len(rec.plan), rec.destination, ph),
        future_objects_text(rec),
        future_state_text(rec, arms),
    )
    return "\n".join(f"{tag} {body}" for tag, body in zip(TAGS, sections, strict=True))


# ------------------------------------------------------------------------------------------ parsing
# What a model generates is read back with the same tags (``annotate eval``, the open-loop metrics).
_NUMBER = r"-?\d+(?:\.\d+)?"


def parse_sections(text: str) -> dict[str, str]:
    """``{tag: body}`` of the tagged lines of a (generated) CoT text; unknown lines are ignored."""
    out: dict[str, str] = {}
    for line in text.splitlines():
        for tag in TAGS:
            if line.startswith(tag):
                out.setdefault(tag, line[len(tag):].strip())
                break
    return out


def parse_feasibility(text: str) -> str | None:
    """"full" | "partial" | "none" from the TASK line's ``Present: ... Missing: ...``; None if unreadable."""
    import re

    m = re.search(r"Present: (.*?)\. Missing: (.*?)\.", parse_sections(text).get("TASK:", ""))
    if m is None:
        return None
    present, missing = m.group(1).strip(), m.group(2).strip()
    if present == "none":
        return "none"
    return "full" if missing == "none" else "partial"


def parse_future_state(text: str) -> dict[str, dict[str, tuple[float, ...]]]:
    """The FUTURE STATE numbers per arm: ``{arm: {"joints": (...), "gripper": (g,), "end_effector": (x, y, z)}}``.

    Arms whose part cannot be read (unknown values, a garbled generation) are left out.
    """
    import re

    body = parse_sections(text).get("FUTURE STATE:", "")
    out: dict[str, dict[str, tuple[float, ...]]] = {}
    pattern = (rf"(\w+) arm joints \(((?:{_NUMBER}, )*{_NUMBER})\) rad, gripper ({_NUMBER}) m, "
               rf"end effector \(({_NUMBER}), ({_NUMBER}), ({_NUMBER})\) m")
    for m in re.finditer(pattern, body):
        out[m.group(1)] = {
            "joints": tuple(float(v) for v in m.group(2).split(", ")),
            "gripper": (float(m.group(3)),),
            "end_effector": (float(m.group(4)), float(m.group(5)), float(m.group(6))),
        }
    return out
