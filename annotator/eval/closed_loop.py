"""``annotate eval``: closed-loop trials of a policy in the simulator, judged from the simulator's state.

Per trial (task, variant, index): the scene of ``annotate sim --seed S`` episode ``index``; every 30 Hz
control step the policy gets the joint state and, if it needs them, its cameras (rendered, JPEG as in
the shards) and the Pose-Object Graph built online; its next action is executed at 150 Hz through the
PD controller (``env``). A trial with targets ends as soon as the judge calls it a success with every
object at rest, otherwise at the time limit. Everything is seeded: the same options give the same
results.json (timings apart).
"""

from __future__ import annotations

import math
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from annotator.eval.env import CONTROL_FPS, EvalError, SimEnv
from annotator.eval.judge import Destination, FinalState, Verdict, judge
from annotator.eval.policies import POLICIES, Observation, make_policy

ROOT = Path(__file__).resolve().parents[2]
# Objects slower than this (m/s) are at rest (a success is only called once everything has settled).
REST_SPEED = 0.05


@dataclass(frozen=True)
class EvalOptions:
    # Task (food_preparation | outfit_selection) and the availability variants to run.
    task: str
    variants: tuple[int, ...]
    # Trials per variant; trial i uses the layout of `annotate sim --seed S` episode i.
    trials: int
    seed: int
    # Output folder (results.json).
    out: Path
    # checkpoint | scripted | hold.
    policy: str = "checkpoint"
    # The checkpoint of `annotate train` (policy checkpoint only).
    checkpoint: Path | None = None
    # Simulated seconds per trial before it is called a failure.
    time_limit_s: float = 8.0
    # Hybrid inference: also regenerate the CoT every K control steps (0: only when the subtask changes).
    cot_every: int = 0
    # Actions of each predicted chunk executed before the policy is asked again (1: every 30 Hz step).
    execute: int = 1
    # Camera resolution (width, height); None: the checkpoint's training images (else 160x120).
    resolution: tuple[int, int] | None = None
    # The pipeline whose [robot] and [graph] build the online graph (default pipelines/sim_<task>.toml).
    pipeline: Path | None = None
    # The command line that produced the results (recorded in results.json).
    command: str = ""

    @classmethod
    def parse(cls, *, task: str, variants: list[int] | tuple[int, ...], trials: int, seed: int, out: Path | str,
              policy: str = "checkpoint", checkpoint: Path | str | None = None, time_limit_s: float = 8.0,
              cot_every: int = 0, execute: int = 1, resolution: str | None = None,
              pipeline: Path | str | None = None, command: str = "") -> EvalOptions:
        """Validate the ``annotate eval`` options; an ``EvalError`` names the bad one."""
        from annotator.sim.tasks import get_task

        spec = get_task(task)
        if not variants:
            raise EvalError("annotate eval: give at least one --variant (1, 2 or 3)")
        for v in variants:
            if isinstance(v, bool) or v not in spec.variants:
                raise EvalError(f"annotate eval: --variant {v!r}: expected one of {sorted(spec.variants)}")
        if isinstance(trials, bool) or not isinstance(trials, int) or trials < 1:
            raise EvalError(f"annotate eval: --trials {trials!r}: expected a positive integer")
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise EvalError(f"annotate eval: --seed {seed!r}: expected a non-negative integer")
        if policy not in POLICIES:
            raise EvalError(f"annotate eval: --policy '{policy}': expected one of {', '.join(POLICIES)}")
        if policy == "checkpoint":
            if checkpoint is None:
                raise EvalError("annotate eval --policy checkpoint: give --checkpoint DIR/checkpoint.pt "
                                "(made by 'annotate train')")
            if not Path(checkpoint).is_file():
                raise EvalError(f"annotate eval --checkpoint {checkpoint}: no such file; run 'annotate train' first")
        if not isinstance(time_limit_s, int | float) or not math.isfinite(time_limit_s) or \
                not 0.5 <= time_limit_s <= 120:
            raise EvalError(f"annotate eval: --time-limit {time_limit_s!r}: expected 0.5 to 120 seconds")
        if cot_every < 0:
            raise EvalError(f"annotate eval: --cot-every {cot_every}: expected 0 (off) or a positive step count")
        if execute < 1:
            raise EvalError(f"annotate eval: --execute {execute}: expected at least 1 action per chunk")
        size = None
        if resolution is not None:
            m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", str(resolution))
            if not m or not (16 <= int(m.group(1)) <= 1920 and 16 <= int(m.group(2)) <= 1440):
                raise EvalError(f"annotate eval: --resolution '{resolution}': expected WIDTHxHEIGHT, e.g. 160x120")
            size = (int(m.group(1)), int(m.group(2)))
        if Path(out).exists() and not Path(out).is_dir():
            raise EvalError(f"annotate eval --out {out}: exists and is not a folder; give a folder for results.json")
        pipe = Path(pipeline) if pipeline is not None else ROOT / "pipelines" / f"sim_{task}.toml"
        if not pipe.is_file():
            raise EvalError(f"annotate eval --pipeline {pipe}: no such file; give the sim pipeline TOML")
        return cls(task, tuple(int(v) for v in variants), int(trials), int(seed), Path(out), policy,
                   Path(checkpoint) if checkpoint is not None else None, float(time_limit_s), int(cot_every),
                   int(execute), size, pipe, command)


@dataclass(frozen=True)
class TrialResult:
    variant: int
    index: int
    verdict: Verdict
    # Control steps run, policy calls, calls that generated a CoT, and their seconds.
    steps: int
    calls: int
    cot_calls: int
    policy_s: float
    cot_s: float
    feasibility: str | None
    grasps: tuple[tuple[int, str, str, bool], ...]
    first_cot: str | None

    def to_dict(self) -> dict[str, Any]:
        return {
            "variant": self.variant, "trial": self.index, "success": self.verdict.success,
            "confusion": self.verdict.confusion, "reason": self.verdict.reason, "steps": self.steps,
            "policy_calls": self.calls, "cot_calls": self.cot_calls, "policy_seconds": round(self.policy_s, 6),
            "cot_seconds": round(self.cot_s, 6), "feasibility": self.feasibility,
            "grasps": [{"step": s, "arm": a, "label": lab, "attach": at} for s, a, lab, at in self.grasps],
            "first_cot": self.first_cot,
        }


def final_state(env: SimEnv, feasibility: str | None) -> FinalState:
    task = env.scene.task
    dest = next(p for p in env.scene.layout if p.label == task.destination.label)
    return FinalState(
        targets=tuple(task.targets),
        present=tuple(env.scene.free_qpos),
        destination=Destination(dest.label, task.destination.shape, dest.xyz, dest.yaw, task.destination.size),
        start={k: tuple(v) for k, v in env.start_poses.items()},
        end={k: tuple(v) for k, v in env.object_positions().items()},
        grasped=tuple(dict.fromkeys(g.label for g in env.grasps if g.attach)),
        held=tuple(v for v in env.held.values() if v is not None),
        feasibility=feasibility,
    )


def trial_seed(seed: int, variant: int, index: int) -> int:
    return int(np.random.SeedSequence([seed, variant, index]).generate_state(1)[0])


def run_trial(opts: EvalOptions, policy: Any, cfg: Any, variant: int, index: int,
              size: tuple[int, int]) -> TrialResult:
    """One trial; the environment is built and closed here."""
    import cv2

    from annotator.eval.online_graph import OnlineGraphBuilder
    from annotator.sim.generate import JPEG_QUALITY

    env = SimEnv.create(opts.task, variant, index, opts.seed, *size)
    try:
        name = f"{opts.task}_v{variant}_s{opts.seed}_t{index:03d}"
        builder = OnlineGraphBuilder(cfg, env.scene, *size, name) if policy.needs_graph else None
        policy.reset(env, trial_seed(opts.seed, variant, index))
        has_targets = any(t in env.scene.free_qpos for t in env.scene.task.targets)
        n_steps = int(round(opts.time_limit_s * CONTROL_FPS))
        queue: list[np.ndarray] = []
        calls = cot_calls = 0
        policy_s = cot_s = 0.0
        steps = n_steps
        for step in range(n_steps):
            if not queue:
                obs = Observation(step, env.state())
                if policy.cameras or builder is not None:
                    graph_cam = (builder.camera,) if builder is not None else ()
                    frame = env.render(tuple(policy.cameras), graph_cam)
                    for c in policy.cameras:
                        ok, jpg = cv2.imencode(".jpg", frame.rgb[c][:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
                        obs.images[c] = jpg.tobytes() if ok else b""
                    if builder is not None:
                        obs.graph = builder.build(obs.state, frame.depth_mm[builder.camera],
                                                  frame.segmentation[builder.camera], step)
                dec = policy.act(obs)
                calls += 1
                policy_s += dec.seconds
                if dec.cot is not None:
                    cot_calls += 1
                    cot_s += dec.seconds
                queue = list(dec.actions)
            env.execute(queue.pop(0))
            if has_targets and judge(final_state(env, None)).success and env.object_speed() < REST_SPEED:
                steps = step + 1
                break
        feas = policy.feasibility()
        verdict = judge(final_state(env, feas))
        first = getattr(policy, "first_cot", None)
        grasps = tuple((g.step, g.arm, g.label, g.attach) for g in env.grasps)
        return TrialResult(variant, index, verdict, steps, calls, cot_calls, policy_s, cot_s, feas, grasps, first)
    finally:
        env.close()


@dataclass(frozen=True)
class EvalResult:
    options: EvalOptions
    trials: tuple[TrialResult, ...]
    wall_s: float
    results_path: Path

    def render(self) -> str:
        from annotator.eval.report import render_table

        return render_table(self) + f"\n  results {self.results_path}"


def run_eval(opts: EvalOptions) -> EvalResult:
    """Run every trial of every variant and write ``opts.out/results.json``."""
    from annotator.config import load_pipeline
    from annotator.eval.report import write_results
    from annotator.progress import progress

    cfg = load_pipeline(opts.pipeline) if opts.pipeline is not None else None
    policy = make_policy(opts.policy, opts.checkpoint, opts.cot_every, opts.execute)
    size = opts.resolution or getattr(policy, "source_size", None) or (160, 120)
    threads = None
    if opts.policy == "checkpoint":
        import torch

        threads = torch.get_num_threads()
        torch.set_num_threads(1)  # a small model: one thread is fastest, and fair on a shared machine
    t0 = time.perf_counter()
    results: list[TrialResult] = []
    try:
        jobs = [(v, i) for v in opts.variants for i in range(opts.trials)]
        for v, i in progress(jobs, desc="eval", unit="trial"):
            results.append(run_trial(opts, policy, cfg, v, i, size))
    finally:
        if threads is not None:
            import torch

            torch.set_num_threads(threads)
    res = EvalResult(opts, tuple(results), time.perf_counter() - t0, opts.out / "results.json")
    write_results(res, size)
    return res
