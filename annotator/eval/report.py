"""``R/results.json`` and the printed tables of ``annotate eval`` (closed loop) and the open-loop metrics.

Per variant: trials, success %, task-confusion %, mean control steps, and the policy's inference rate:
``hybrid`` = policy calls per second of policy time over the whole trial (CoT at the first step and at
subtask changes only), ``always-CoT`` = the rate if every call generated the CoT (one over the mean
time of the calls that did). Rendering and the online graph are not part of either.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any


def variant_summary(trials: Sequence[Any]) -> dict[str, Any]:
    n = len(trials)
    calls = sum(t.calls for t in trials)
    pol_s = sum(t.policy_s for t in trials)
    cot_calls = sum(t.cot_calls for t in trials)
    cot_s = sum(t.cot_s for t in trials)
    return {
        "trials": n,
        "success_pct": 100.0 * sum(t.verdict.success for t in trials) / n if n else 0.0,
        "confusion_pct": 100.0 * sum(t.verdict.confusion for t in trials) / n if n else 0.0,
        "mean_steps": sum(t.steps for t in trials) / n if n else 0.0,
        "hybrid_hz": round(calls / pol_s, 3) if pol_s > 0 else None,
        "always_cot_hz": round(cot_calls / cot_s, 3) if cot_s > 0 else None,
        "cot_calls_per_trial": cot_calls / n if n else 0.0,
    }


def summaries(res: Any) -> dict[int, dict[str, Any]]:
    return {v: variant_summary([t for t in res.trials if t.variant == v]) for v in res.options.variants}


def _opt(v: float | None, fmt: str = "{:.1f}") -> str:
    return "-" if v is None else fmt.format(v)


def render_table(res: Any) -> str:
    """The closed-loop table (one row per variant, plus the mean)."""
    from annotator.sim.tasks import get_task

    o = res.options
    task = get_task(o.task)
    head = f"{'variant':<28} {'trials':>6} {'success %':>9} {'confusion %':>11} {'mean steps':>10} " \
           f"{'hybrid Hz':>9} {'always-CoT Hz':>13}"
    lines = [f"eval {o.policy} on {o.task} (seed {o.seed}, time limit {o.time_limit_s:g} s)", head]
    rows = summaries(res)
    for v, s in rows.items():
        present = [t for t in task.targets if t in task.variants[v]]
        name = f"{v} ({' & '.join(present) or 'nothing'})"
        lines.append(f"{name:<28} {s['trials']:>6} {s['success_pct']:>9.1f} {s['confusion_pct']:>11.1f} "
                     f"{s['mean_steps']:>10.1f} {_opt(s['hybrid_hz']):>9} {_opt(s['always_cot_hz']):>13}")
    if len(rows) > 1:
        avg = {k: sum(r[k] for r in rows.values()) / len(rows) for k in ("success_pct", "confusion_pct", "mean_steps")}
        lines.append(f"{'avg':<28} {sum(r['trials'] for r in rows.values()):>6} {avg['success_pct']:>9.1f} "
                     f"{avg['confusion_pct']:>11.1f} {avg['mean_steps']:>10.1f}")
    lines.append(f"  wall {res.wall_s:.1f} s")
    return "\n".join(lines)


def write_results(res: Any, size: tuple[int, int]) -> Path:
    """``results.json``: the command, the options, per-variant summaries and every trial."""
    from annotator.workdir import atomic_write_json

    options = {k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(res.options).items()}
    options["variants"] = list(res.options.variants)
    options["resolution"] = list(size)
    doc = {
        "format": "graphcot-annotator.eval/1",
        "command": res.options.command,
        "options": options,
        "variants": {str(v): s for v, s in summaries(res).items()},
        "trials": [t.to_dict() for t in res.trials],
        "wall_seconds": round(res.wall_s, 3),
    }
    atomic_write_json(res.results_path, doc)
    return res.results_path


def render_open_loop(rows: dict[str, Any]) -> str:
    """The open-loop table: one row per checkpoint (e.g. full / --ablate graph / --ablate cot)."""
    head = f"{'model':<14} {'rows':>5} {'action MSE':>10} {'w/ CoT':>8} {'hold MSE':>9} {'ratio':>6} " \
           f"{'CoT tok acc':>11} {'FS joints rad':>13} {'FS EE m':>8} {'FS parsed':>9}"
    lines = [head]
    for name, m in rows.items():
        lines.append(
            f"{name:<14} {m['rows']:>5} {m['action_mse']:>10.4f} {_opt(m['action_mse_with_cot'], '{:.4f}'):>8} "
            f"{m['hold_mse']:>9.4f} {m['ratio_to_hold']:>6.3f} {_opt(m['cot_token_accuracy'], '{:.3f}'):>11} "
            f"{_opt(m['future_joint_mae_rad'], '{:.3f}'):>13} {_opt(m['future_ee_error_m'], '{:.3f}'):>8} "
            f"{m['future_parsed']:>4}/{m['future_generated']:<4}")
    return "\n".join(lines)
