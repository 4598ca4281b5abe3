"""Closed-loop evaluation (``annotate eval``): the judge on hand-made final states, the scripted and hold
references in the live simulator (they prove the judge), task confusion through the grasp rule, the
online graph against the simulator's truth, the checkpoint policy's hybrid CoT, and the open-loop
metrics and ablations of ``annotate train``."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from annotator.cot.record import Target
from annotator.cot.render import parse_feasibility, parse_future_state
from annotator.cot.template import Phraser, task_text
from annotator.eval.closed_loop import EvalOptions, run_eval, run_trial
from annotator.eval.env import EvalError, SimEnv
from annotator.eval.judge import Destination, FinalState, judge
from annotator.eval.policies import ScriptedPolicy

ROOT = Path(__file__).resolve().parent.parent
PLATE = Destination("plate", "plate", (0.42, 0.0, 0.758), 0.0, (0.26, 0.26, 0.016))
START = {"egg": (0.42, 0.27, 0.77), "tomato": (0.62, -0.19, 0.78), "pepper": (0.42, -0.27, 0.772)}


def _state(**kw: object) -> FinalState:
    base: dict[str, object] = dict(targets=("fish", "pepper"), present=("egg", "tomato", "pepper"), destination=PLATE,
                                   start=START, end=dict(START, pepper=(0.45, -0.05, 0.79)), grasped=("pepper",),
                                   held=(), feasibility=None)
    base.update(kw)
    return FinalState(**base)  # type: ignore[arg-type]


# ----------------------------------------------------------------------------------------- judge
def test_judge_target_on_the_plate_is_a_success() -> None:
    v = judge(_state())
    assert v.success and not v.confusion and v.reason == ""


def test_judge_fails_a_target_off_the_plate_or_still_held() -> None:
    assert judge(_state(end=dict(START, pepper=(0.42, -0.2, 0.79)))).reason == "the pepper is not on the plate"
    assert judge(_state(end=dict(START, pepper=(0.45, -0.05, 1.05)))).success is False  # above, not on it
    assert judge(_state(held=("pepper",))).reason == "still holding the pepper"


def test_judge_fails_a_moved_distractor_without_confusion() -> None:
    v = judge(_state(end=dict(START, pepper=(0.45, -0.05, 0.79), egg=(0.42, 0.23, 0.77))))
    assert not v.success and not v.confusion and "egg" in v.reason
    # a few millimetres of settling is not a move
    assert judge(_state(end=dict(START, pepper=(0.45, -0.05, 0.79), egg=(0.425, 0.272, 0.768)))).success


def test_judge_calls_a_grasped_distractor_task_confusion() -> None:
    v = judge(_state(grasped=("egg", "pepper")))
    assert not v.success and v.confusion and v.reason == "grasped the non-target egg"


def test_judge_without_targets_needs_no_grasp_and_a_stated_infeasibility() -> None:
    none = dict(present=("egg", "tomato"), start={k: START[k] for k in ("egg", "tomato")},
                end={k: START[k] for k in ("egg", "tomato")}, grasped=())
    assert judge(_state(**none, feasibility="none")).success
    assert "stated feasibility is nothing" in judge(_state(**none, feasibility=None)).reason
    assert not judge(_state(**none, feasibility="partial")).success
    v = judge(_state(**{**none, "grasped": ("egg",)}, feasibility="none"))
    assert not v.success and v.confusion


def test_judge_basket_is_inside_its_walls() -> None:
    basket = Destination("basket", "basket", (0.36, 0.0, 0.785), 0.5, (0.26, 0.34, 0.07))
    c, s = np.cos(0.5), np.sin(0.5)
    inside = (0.36 + c * 0.1 - s * 0.15, 0.0 + s * 0.1 + c * 0.15, 0.77)  # local (0.1, 0.15): inside
    outside = (0.36 + c * 0.15, 0.0 + s * 0.15, 0.77)  # local (0.15, 0): past the 0.13 wall
    assert basket.contains(np.array(inside)) and not basket.contains(np.array(outside))
    assert not basket.contains(np.array((inside[0], inside[1], 0.9)))


def test_feasibility_and_future_state_are_read_back_from_the_cot_format() -> None:
    targets = (Target("fish", ("river food",)), Target("pepper", ("spicy",)))
    ph = Phraser(0, "ep", 0)
    for present, missing, want in ((["fish", "pepper"], [], "full"), (["pepper"], ["fish"], "partial"),
                                   ([], ["fish", "pepper"], "none")):
        text = f"SCENE: I see an egg.\nTASK: {task_text('I want to eat spicy river food.', targets, present, missing, ph)}"
        assert parse_feasibility(text) == want
    assert parse_feasibility("SCENE: I see an egg and a pl") is None  # a truncated generation says nothing
    fs = ("FUTURE STATE: frame 30: left arm joints (0.100, -0.200, 0.300, -2.400, 0.000, 2.000, 0.800) rad, "
          "gripper 0.040 m, end effector (0.300, 0.240, 1.100) m; right arm joints unknown rad, gripper 0.040 m, "
          "end effector unknown m.")
    got = parse_future_state(fs)
    assert list(got) == ["left"] and got["left"]["joints"][3] == -2.4 and got["left"]["end_effector"] == (0.3, 0.24, 1.1)


def test_options_name_the_bad_one(tmp_path: Path) -> None:
    def parse(**kw: object) -> EvalOptions:
        base: dict[str, object] = dict(task="food_preparation", variants=(1,), trials=1, seed=0, out=tmp_path,
                                       policy="hold")
        return EvalOptions.parse(**{**base, **kw})  # type: ignore[arg-type]

    for kw, words in (({"variants": (4,)}, "--variant 4"), ({"trials": 0}, "--trials"), ({"policy": "x"}, "--policy"),
                      ({"policy": "checkpoint"}, "--checkpoint"), ({"time_limit_s": float("nan")}, "--time-limit"),
                      ({"policy": "checkpoint", "checkpoint": tmp_path / "no.pt"}, "no such file"),
                      ({"resolution": "big"}, "--resolution")):
        with pytest.raises(EvalError, match=words.replace("-", r"\-")):
            parse(**kw)


# ------------------------------------------------------------------------------- live simulator
@pytest.mark.slow
def test_scripted_succeeds_and_hold_fails_on_every_variant(tmp_path: Path) -> None:
    for task in ("food_preparation", "outfit_selection"):
        res = run_eval(EvalOptions.parse(task=task, variants=(1, 2, 3), trials=2, seed=3, out=tmp_path / task,
                                         policy="scripted"))
        for v in (1, 2, 3):
            ts = [t for t in res.trials if t.variant == v]
            assert sum(t.verdict.success for t in ts) / len(ts) >= 0.95, [t.verdict for t in ts]
            assert not any(t.verdict.confusion for t in ts)
        # the targets were really carried: grasped, then released
        carried = {g[2] for t in res.trials if t.variant == 1 for g in t.grasps if not g[3]}
        assert carried == {"fish", "pepper"} if task == "food_preparation" else {"t-shirt", "shorts"}
        hold = run_eval(EvalOptions.parse(task=task, variants=(1, 2), trials=2, seed=3, out=tmp_path / f"h{task}",
                                          policy="hold", time_limit_s=3.0))
        assert all(not t.verdict.success and not t.grasps for t in hold.trials)


@pytest.mark.slow
def test_cli_writes_results_and_a_table_and_is_deterministic(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    outs = []
    for k in range(2):
        r = subprocess.run([sys.executable, "-m", "annotator.cli", "eval", "--policy", "scripted", "--task",
                            "outfit_selection", "--variant", "2", "3", "--trials", "1", "--seed", "5", "--out",
                            str(tmp_path / f"R{k}")], capture_output=True, text=True, env=env, timeout=300)
        assert r.returncode == 0, r.stderr
        assert "success %" in r.stdout and "2 (t-shirt)" in r.stdout and "3 (nothing)" in r.stdout
        doc = json.loads((tmp_path / f"R{k}" / "results.json").read_text())
        assert doc["command"].startswith("annotate eval --policy scripted")
        assert doc["variants"]["2"]["success_pct"] == 100.0 and doc["variants"]["3"]["success_pct"] == 100.0
        outs.append([{k2: v for k2, v in t.items() if "seconds" not in k2} for t in doc["trials"]])
    assert outs[0] == outs[1]
    bad = subprocess.run([sys.executable, "-m", "annotator.cli", "eval", "--policy", "scripted", "--variant", "7",
                          "--out", str(tmp_path / "bad")], capture_output=True, text=True, env=env, timeout=120)
    assert bad.returncode == 2 and "--variant 7" in bad.stderr and not (tmp_path / "bad").exists()


class _WrongObjects(ScriptedPolicy):
    """The teleoperator told that the egg and the tomato are the targets."""

    def reset(self, env: SimEnv, seed: int) -> None:
        from annotator.sim import teleop

        super().reset(env, seed)
        wrong = dataclasses.replace(env.scene.task, targets=("egg", "tomato"))
        self.plan = teleop.make_plan(wrong, env.scene.layout)


def test_grasping_a_distractor_is_task_confusion(tmp_path: Path) -> None:
    opts = EvalOptions.parse(task="food_preparation", variants=(3,), trials=1, seed=0, out=tmp_path, policy="scripted")
    res = run_trial(opts, _WrongObjects(), None, 3, 0, (160, 120))
    assert res.verdict.confusion and not res.verdict.success
    assert {g[2] for g in res.grasps if g[3]} <= {"egg", "tomato"} and res.grasps


def test_online_graph_places_objects_at_the_simulators_truth() -> None:
    from annotator.config import load_pipeline
    from annotator.eval.online_graph import OnlineGraphBuilder

    cfg = load_pipeline(ROOT / "pipelines" / "sim_food_preparation.toml")
    env = SimEnv.create("food_preparation", 1, 0, 0, 160, 120)
    try:
        b = OnlineGraphBuilder(cfg, env.scene, 160, 120, "t")
        frame = env.render((), ("head",))
        g = b.build(env.state(), frame.depth_mm["head"], frame.segmentation["head"], 0)
        # [graph] temporal = "causal": an object becomes a node at its second detection (one step late).
        assert "object" not in g.node_types
        g = b.build(env.state(), frame.depth_mm["head"], frame.segmentation["head"], 1)
        assert g.node_pos.shape == (len(g.node_types), 3) and g.edges.shape[1] == 2
        truth = env.object_positions()
        objs = [i for i, t in enumerate(g.node_types) if t == "object" and g.node_labels[i] in truth]
        assert {g.node_labels[i] for i in objs} == set(truth)
        for i in objs:
            assert g.node_valid[i]
            assert np.linalg.norm(g.node_pos[i] - truth[g.node_labels[i]]) < 0.03, g.node_labels[i]
        assert g.held == (None, None)
    finally:
        env.close()


# ------------------------------------------------------------------- checkpoint, open loop, ablations
@pytest.fixture(scope="module")
def synth_shards(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from _synthetic import make_work

    from annotator.shards.builder import build_shards

    s = make_work(tmp_path_factory.mktemp("synth"), n_episodes=4, frames=40, row_group_rows=8)
    out = tmp_path_factory.mktemp("shards") / "S"
    build_shards(s.work, s.cfg, s.episodes, out)
    return out


FAST = {"d_model": 32, "image_size": (32, 24), "patch": 8, "batch_size": 8, "max_cot_tokens": 64}


def test_open_loop_metrics_and_ablations(synth_shards: Path, tmp_path: Path) -> None:
    import torch

    from annotator.eval.metrics import OpenLoopOptions, open_loop_metrics
    from annotator.train.loop import TrainOptions, train_model
    from annotator.train.policy import GraphCoTPolicy

    m = {}
    for ablate in ("", "graph", "cot"):
        r = train_model(TrainOptions(shards=synth_shards, out=tmp_path / (ablate or "full"), steps=20, seed=0,
                                     ablate=ablate, **FAST))  # type: ignore[arg-type]
        m[ablate] = open_loop_metrics(OpenLoopOptions(shards=synth_shards, checkpoint=r.checkpoint, future_rows=1))
    full = m[""]
    assert full["rows"] > 0 and full["hold_mse"] > 0 and full["action_mse"] > 0
    assert full["ratio_to_hold"] == pytest.approx(full["action_mse"] / full["hold_mse"])
    assert 0.0 < full["cot_token_accuracy"] <= 1.0 and full["action_mse_with_cot"] is not None
    assert m["cot"]["cot_token_accuracy"] is None and m["cot"]["action_mse_with_cot"] is None
    log = json.loads((tmp_path / "cot" / "train_log.json").read_text())["steps"]
    assert all(s["cot_applied"] == 0.0 for s in log)
    # without the graph, the model's output does not depend on the graph at all
    pol = GraphCoTPolicy.load(tmp_path / "graph" / "checkpoint.pt")
    assert not pol.model.cfg.use_graph and GraphCoTPolicy.load(tmp_path / "full" / "checkpoint.pt").model.cfg.use_graph
    from annotator.train.dataset import DatasetOptions, ShardDataset, collate

    ds = ShardDataset(synth_shards, DatasetOptions(image_size=(32, 24), shuffle_buffer=0, loop=False))
    batch = collate([s for _, s in zip(range(4), ds, strict=False)])
    moved = {**batch, "node_pos": batch["node_pos"] + 1.0}
    with torch.no_grad():
        a = pol.model.encode(batch, None).hidden
        b = pol.model.encode(moved, None).hidden
    assert torch.allclose(a, b)
    # the same split, seed and steps: the full model's run is reproducible
    again = train_model(TrainOptions(shards=synth_shards, out=tmp_path / "again", steps=20, seed=0, **FAST))  # type: ignore[arg-type]
    assert open_loop_metrics(OpenLoopOptions(shards=synth_shards, checkpoint=again.checkpoint,
                                             future_rows=1))["action_mse"] == pytest.approx(full["action_mse"])


def test_train_cli_prints_the_open_loop_table_and_rejects_a_bad_ablation(synth_shards: Path, tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "annotator.cli", "train", "--shards", str(synth_shards), "--steps", "3",
           "--batch-size", "4"]
    r = subprocess.run([*cmd, "--out", str(tmp_path / "g"), "--ablate", "graph"], capture_output=True, text=True,
                       env=env, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "open loop on the validation split" in r.stdout and "hold MSE" in r.stdout and "graph" in r.stdout
    assert json.loads((tmp_path / "g" / "open_loop.json").read_text())["use_graph"] is False
    bad = subprocess.run([*cmd, "--out", str(tmp_path / "b"), "--ablate", "vision"], capture_output=True, text=True,
                         env=env, timeout=120)
    assert bad.returncode == 2 and "--ablate" in bad.stderr and not (tmp_path / "b").exists()
    # the same metrics on demand, from the checkpoint
    ev = [sys.executable, "-m", "annotator.cli", "eval", "--out", str(tmp_path / "E")]
    r = subprocess.run([*ev, "--open-loop", "--checkpoint", str(tmp_path / "g" / "checkpoint.pt"), "--shards",
                        str(synth_shards)], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "E" / "open_loop.json").read_text()) == \
        json.loads((tmp_path / "g" / "open_loop.json").read_text())
    # a file that is not a checkpoint: one line, exit 2
    (tmp_path / "junk.pt").write_text("not a checkpoint")
    r = subprocess.run([*ev, "--checkpoint", str(tmp_path / "junk.pt"), "--trials", "1"], capture_output=True,
                       text=True, env=env, timeout=300)
    assert r.returncode == 2 and "not a checkpoint of 'annotate train'" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


@pytest.mark.slow
def test_checkpoint_policy_runs_closed_loop_with_hybrid_cot(staged_work, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    from annotator.shards.builder import build_shards
    from annotator.train.loop import TrainOptions, train_model
    from annotator.workdir import Workdir

    work = Workdir(staged_work("cot"))
    build_shards(work, work.load_pipeline(), work.episodes(), tmp_path / "S")
    r = train_model(TrainOptions(shards=tmp_path / "S", out=tmp_path / "run", steps=5, seed=0, **FAST))  # type: ignore[arg-type]
    opts = EvalOptions.parse(task="food_preparation", variants=(1,), trials=1, seed=9, out=tmp_path / "R",
                             policy="checkpoint", checkpoint=r.checkpoint, time_limit_s=0.5, cot_every=10)
    res = run_eval(opts)
    (t,) = res.trials
    assert t.steps == 15 and t.calls == 15
    assert t.cot_calls == 2 and isinstance(t.first_cot, str)  # the first step, and step 10 (--cot-every 10)
    doc = json.loads((tmp_path / "R" / "results.json").read_text())
    s = doc["variants"]["1"]
    assert s["hybrid_hz"] > s["always_cot_hz"] > 0 and doc["options"]["resolution"] == [160, 120]
