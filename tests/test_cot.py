"""The cot stage on synthetic episodes with known motion, and on simulated episodes of all six variants.

The synthetic work folders (``make_episode``) have a scripted bimanual pick-and-place whose grasp
frames, held objects and detections are known by construction; the simulated ones are checked
against the simulator's metadata (test side only).
"""

from __future__ import annotations

import json
import re
import shutil
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from _synthetic import stub_urdf
from hypothesis import given, settings
from hypothesis import strategies as st

from annotator.config import PipelineConfig, load_pipeline
from annotator.cot.motion import future_frames, gripper_intervals
from annotator.cot.render import TAGS
from annotator.errors import ConfigError
from annotator.schemas import SCHEMA_DIR
from annotator.stages.runner import run_stage
from annotator.workdir import Workdir

ROOT = Path(__file__).resolve().parent.parent
FOOD_TOML = ROOT / "pipelines" / "sim_food_preparation.toml"
FOOD_JOINTS = load_pipeline(FOOD_TOML).robot.joints

OPEN, CLOSED_FISH, CLOSED_PEPPER = 0.04, 0.0275, 0.022
PLATE = (0.34, 0.0, 0.76)
START = {"fish": (0.50, 0.20, 0.78), "pepper": (0.52, -0.22, 0.78), "egg": (0.62, 0.30, 0.78),
         "tomato": (0.62, -0.30, 0.78), "plate": PLATE}
EE_HOME = {"left": (0.30, 0.35, 1.00), "right": (0.30, -0.35, 1.00)}


@dataclass(frozen=True)
class Script:
    """One arm's scripted grasp: reach the object, close, carry to the plate, open, go home."""

    arm: str
    target: str
    close: int  # first frame at which the finger is below 0.036
    open: int  # first frame at which it is above 0.038 again
    width: float


def toml_text(urdf: Path, **cot: Any) -> str:
    """The food pipeline with a stand-in URDF and [cot] overrides (a dotted key per override)."""
    text = FOOD_TOML.read_text()
    text = re.sub(r'(?m)^urdf = .*$', f'urdf = "{urdf}"', text)
    head, rest = text.split("[cot]\n", 1)
    section, tail = rest.split("\n[", 1)
    kept = [ln for ln in section.splitlines() if ln.split("=")[0].strip() not in cot]
    lines = [f"{key} = {json.dumps(value)}" for key, value in cot.items()]
    return head + "[cot]\n" + "\n".join(lines + kept) + "\n\n[" + tail


def write_pipeline(root: Path, **cot: Any) -> PipelineConfig:
    root.mkdir(parents=True, exist_ok=True)
    urdf = root / "robot.urdf"
    urdf.write_text(stub_urdf(FOOD_JOINTS, name="stub"))
    toml = root / "pipeline.toml"
    openai = {k[len("openai."):]: v for k, v in cot.items() if k.startswith("openai.")}
    plain = {k: v for k, v in cot.items() if not k.startswith("openai.")}
    text = toml_text(urdf, **plain)
    if openai:
        text += "\n[cot.openai]\n" + "\n".join(f"{k} = {json.dumps(v)}" for k, v in openai.items()) + "\n"
    toml.write_text(text)
    return load_pipeline(toml)


def _finger(n: int, s: Script | None) -> np.ndarray:
    f = np.full(n, OPEN)
    if s is None:
        return f
    for t in range(n):
        if s.close - 3 <= t < s.close:  # closing: still above the threshold
            f[t] = OPEN - (OPEN - 0.0365) * (t - s.close + 4) / 4
        elif s.close <= t < s.open:
            f[t] = max(s.width, 0.0355 - 0.003 * (t - s.close))
        elif t >= s.open:
            f[t] = OPEN
    return f


def _lerp(a: tuple[float, ...], b: tuple[float, ...], u: float) -> tuple[float, float, float]:
    u = min(max(u, 0.0), 1.0)
    return (a[0] + (b[0] - a[0]) * u, a[1] + (b[1] - a[1]) * u, a[2] + (b[2] - a[2]) * u)


def _ee(t: int, arm: str, s: Script | None) -> tuple[float, float, float]:
    home = EE_HOME[arm]
    if s is None:
        return home
    grasp = (START[s.target][0], START[s.target][1], START[s.target][2] + 0.01)
    place = (PLATE[0], 0.055 if arm == "left" else -0.055, PLATE[2] + 0.05)
    if t <= s.close:
        return _lerp(home, grasp, t / s.close)
    if t <= s.open:
        return _lerp(grasp, place, (t - s.close) / max(s.open - s.close - 3, 1))
    return _lerp(place, home, (t - s.open) / 15)


def _bbox(p: tuple[float, float, float]) -> list[float]:
    u, v = 80.0 - 200.0 * p[1], 60.0 + 100.0 * (0.8 - p[2]) + 40.0 * (p[0] - 0.5)
    return [u - 6.0, v - 5.0, u + 6.0, v + 5.0]


GRAPH_SCHEMA = pa.schema([
    ("frame_index", pa.int64()), ("stamp_ns", pa.int64()),
    ("node_positions", pa.list_(pa.list_(pa.float64(), 3))), ("node_types", pa.list_(pa.string())),
    ("node_labels", pa.list_(pa.string())), ("node_valid", pa.list_(pa.bool_())),
    ("node_reason", pa.list_(pa.string())), ("edge_index", pa.list_(pa.list_(pa.int32(), 2))),
    ("detections", pa.list_(pa.struct([
        ("label", pa.string()), ("score", pa.float32()), ("bbox", pa.list_(pa.float32(), 4)),
        ("depth_m", pa.float32()), ("point_cam", pa.list_(pa.float64(), 3)),
        ("point_base", pa.list_(pa.float64(), 3)), ("valid", pa.bool_()), ("reason", pa.string()),
        ("node", pa.int32())]))),
    ("camera_poses", pa.list_(pa.struct([("camera", pa.string()), ("T_base_cam", pa.list_(pa.float64(), 16))]))),
])


def _jpeg(t: int) -> bytes:
    import cv2

    img = np.zeros((24, 32, 3), np.uint8)
    img[:, :, 0] = (t * 7) % 256
    img[(t // 30) % 24, :, 1] = 255
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    return bytes(buf)


def make_episode(root: Path, scripts: tuple[Script, ...], present: tuple[str, ...], n: int = 100,
                 missed: dict[int, tuple[str, ...]] | None = None,
                 ghosts: dict[int, tuple[str, ...]] | None = None,
                 hidden_while_held: tuple[int, int] | None = None,
                 episode: str = "ep0", **cot: Any) -> tuple[Workdir, PipelineConfig, str]:
    """A work folder with ingest (head JPEGs), align (state) and graph (EE nodes, detections) done.

    ``missed``: frame -> labels the detector misses; ``ghosts``: frame -> labels it reports falsely;
    ``hidden_while_held``: (from, to) frames in which a held object is not detected.
    """
    cfg = write_pipeline(root, **cot)
    work = Workdir(root / "work")
    work.save_pipeline(cfg)
    joints = cfg.robot.joints
    by_arm = {s.arm: s for s in scripts}
    state = np.zeros((n, len(joints)))
    for j, name in enumerate(joints):
        if name.endswith("finger_joint"):
            state[:, j] = _finger(n, by_arm.get(name.split("_")[0]))
        else:
            state[:, j] = 0.1 * j + 0.3 * np.sin(np.arange(n) / 20.0 + j)
    stamps = 1_000_000_000 + np.arange(n, dtype=np.int64) * 33_333_333

    ing = work.stage_dir(episode, "ingest")
    (ing / "streams").mkdir(parents=True)
    from annotator import schemas

    rgb = {"stamp_ns": stamps.tolist(), "log_time_ns": stamps.tolist(), "frame_id": ["head"] * n,
           "encoding": ["jpeg"] * n, "width": [32] * n, "height": [24] * n, "step": [0] * n,
           "data": [_jpeg(t) for t in range(n)]}
    rgb["log_seq"], rgb["size"] = [0] * n, [len(d) for d in rgb["data"]]
    pq.write_table(pa.table(rgb, schema=schemas.schema("ingest_image")), ing / "streams" / "head.rgb.parquet")
    work.mark_done(episode, "ingest", "test", "test", {})

    al = work.stage_dir(episode, "align")
    al.mkdir(parents=True)
    pq.write_table(pa.table({
        "frame_index": pa.array(np.arange(n), pa.int64()), "stamp_ns": pa.array(stamps),
        "valid": [True] * n, "head.rgb.row": pa.array(np.arange(n), pa.int64()),
        "state": pa.array(state.tolist(), pa.list_(pa.float64(), len(joints))), "state.valid": [True] * n,
    }), al / "frames.parquet")
    work.mark_done(episode, "align", "test", work.marker_hash(episode, "ingest"), {})

    rows = []
    for t in range(n):
        nodes: list[list[float]] = []
        types, labels = [], []
        ee_pos = {}
        for arm in ("left", "right"):
            e = _ee(t, arm, by_arm.get(arm))
            ee_pos[arm] = e
            for k in range(7):
                nodes.append([0.1 + 0.02 * k, e[1] * k / 7, 0.9 + 0.01 * k])
                types.append("joint")
                labels.append(f"{arm}_joint{k + 1}")
            nodes.append(list(e))
            types.append("end_effector")
            labels.append(f"{arm}_tcp")
        dets = []
        for label in (*present, "plate"):
            held = next((s for s in scripts if s.target == label and s.close <= t), None)
            if held is not None and t < held.open:
                p = (ee_pos[held.arm][0], ee_pos[held.arm][1], ee_pos[held.arm][2] - 0.01)
            elif held is not None:
                p = (PLATE[0], 0.055 if held.arm == "left" else -0.055, PLATE[2] + 0.03)
            else:
                p = START[label]
            if label in (missed or {}).get(t, ()):
                continue
            if (hidden_while_held and held is not None and hidden_while_held[0] <= t < hidden_while_held[1]
                    and t < held.open):
                continue
            dets.append((label, p))
        for label in (ghosts or {}).get(t, ()):
            dets.append((label, START["fish"] if label == "fish" else (0.6, 0.0, 0.78)))
        recs = []
        for label, p in dets:
            recs.append({"label": label, "score": 0.9, "bbox": _bbox(p), "depth_m": 1.0, "point_cam": [0.0, 0.0, 1.0],
                         "point_base": list(p), "valid": True, "reason": "", "node": len(nodes)})
            nodes.append(list(p))
            types.append("object")
            labels.append(label)
        rows.append({"frame_index": t, "stamp_ns": int(stamps[t]), "node_positions": nodes, "node_types": types,
                     "node_labels": labels, "node_valid": [True] * len(nodes), "node_reason": [""] * len(nodes),
                     "edge_index": [], "detections": recs, "camera_poses": []})
    gr = work.stage_dir(episode, "graph")
    gr.mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist(rows, schema=GRAPH_SCHEMA), gr / "graph.parquet")
    work.mark_done(episode, "graph", "test", work.marker_hash(episode, "align"), {})
    return work, cfg, episode


FULL = (Script("left", "fish", 30, 60, CLOSED_FISH), Script("right", "pepper", 40, 75, CLOSED_PEPPER))


def read_cot(work: Workdir, episode: str) -> tuple[pa.Table, list[dict[str, Any]]]:
    table = pq.read_table(work.stage_dir(episode, "cot") / "cot.parquet")
    return table, [json.loads(s) for s in table.column("json").to_pylist()]


def validator() -> Any:
    import jsonschema
    spec = json.loads((SCHEMA_DIR / "cot_record.json").read_text())
    jsonschema.Draft202012Validator.check_schema(spec)
    return jsonschema.Draft202012Validator(spec)


def best_detections(graph: pa.Table, t: int) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for d in graph.column("detections")[t].as_py():
        if d["label"] not in out or d["score"] > out[d["label"]]["score"]:
            out[d["label"]] = d
    return out


def expected_step(scripts: tuple[Script, ...], t: int) -> tuple[str, str, str] | None:
    """The first (subtask, arm, target) not completed at t, from the script's own event frames."""
    steps = sorted([(s.close, "pick", s) for s in scripts] + [(s.open, "place", s) for s in scripts],
                   key=lambda x: x[0])
    for done, kind, s in steps:
        if done > t:
            return (kind, s.arm, s.target)
    return None


# ----------------------------------------------------------------------------------------------- synthetic


@pytest.fixture(scope="module")
def full_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Workdir, PipelineConfig, str, dict[str, Any]]:
    root = tmp_path_factory.mktemp("cot_full")
    work, cfg, ep = make_episode(root, FULL, ("egg", "tomato", "fish", "pepper"), missed={3: ("fish",)},
                                 hidden_while_held=(45, 61))
    res = run_stage("cot", ep, cfg, work)
    return work, cfg, ep, res.stats


def test_full_episode_plan_and_subtasks_follow_the_motion(full_run: Any) -> None:
    work, cfg, ep, stats = full_run
    table, recs = read_cot(work, ep)
    assert table.num_rows == 100 and table.column("frame_index").to_pylist() == list(range(100))
    v = validator()
    for r in recs:
        v.validate(r)
    r0 = recs[0]
    assert r0["targets_present"] == ["fish", "pepper"] and r0["targets_missing"] == [] and r0["feasibility"] == "full"
    # Ordered by completion: both picks (closings at 30 and 40), then both places (openings at 60, 75).
    assert [(s["subtask"], s["arm"], s["target"]) for s in r0["plan"]] == [
        ("pick", "left", "fish"), ("pick", "right", "pepper"), ("place", "left", "fish"), ("place", "right", "pepper")]
    for t, r in enumerate(recs):
        # Feasibility is the episode start's, on every frame, even while the fish is out of view.
        assert (r["targets_present"], r["targets_missing"]) == (["fish", "pepper"], [])
        exp = expected_step(FULL, t)
        cur = r["current_subtask"]
        assert (None if cur is None else (cur["subtask"], cur["arm"], cur["target"])) == exp, t
    assert "fish" not in recs[50]["objects_seen"]  # hidden in the gripper at frame 50
    assert stats["assignments"] == {"fish": "left", "pepper": "right"} and stats["arm_fallbacks"] == 0
    assert stats["grasps"] == 2 and stats["frames"] == 100


def test_future_fields_equal_the_graph_and_state_at_t_prime(full_run: Any) -> None:
    work, cfg, ep, stats = full_run
    graph = pq.read_table(work.stage_dir(ep, "graph") / "graph.parquet")
    frames = pq.read_table(work.stage_dir(ep, "align") / "frames.parquet")
    state = frames.column("state").to_pylist()
    table, recs = read_cot(work, ep)
    dt, n = cfg.cot.delta_t, graph.num_rows
    n_clamped = 0
    for t, r in enumerate(recs):
        t1 = min((t // dt) * dt + dt, n - 1)
        t2 = min(t + dt, n - 1)
        assert (r["future_frame"], r["future_state_frame"]) == (t1, t2)
        clamped = (t // dt) * dt + dt > n - 1 or t + dt > n - 1
        assert r["clamped"] == clamped == table.column("clamped")[t].as_py()
        n_clamped += clamped
        best = best_detections(graph, t1)
        for o in r["future_objects"]:
            d = best.get(o["label"])
            assert o["position"] == (d["point_base"] if d else None)
            assert o["bbox"] == (d["bbox"] if d else None)
        assert [o["label"] for o in r["future_objects"]] == ["fish", "pepper"]
        assert r["future_state"]["joints"] == state[t2]
        labels = graph.column("node_labels")[t2].as_py()
        pos = graph.column("node_positions")[t2].as_py()
        for e in r["future_state"]["end_effectors"]:
            assert e["position"] == pos[labels.index(e["name"])]
    assert n_clamped == stats["clamped"] == 100 - 70  # t'' = t + 30 > 99 from t = 70 on
    # The pepper is held out of view at t' = 60 (hidden 45..60): its future is unknown, not stale.
    assert recs[35]["future_frame"] == 60
    assert next(o for o in recs[35]["future_objects"] if o["label"] == "pepper") == {
        "label": "pepper", "position": None, "bbox": None}
    assert "pepper not visible" in table.column("text")[35].as_py().split("\n")[5]
    assert next(o for o in recs[35]["future_objects"] if o["label"] == "fish")["position"] is not None


def test_text_has_tagged_sections_and_fixed_precision(full_run: Any) -> None:
    work, cfg, ep, _ = full_run
    table, recs = read_cot(work, ep)
    texts = table.column("text").to_pylist()
    for text, r in zip(texts, recs, strict=True):
        lines = text.split("\n")
        assert [ln.split(":")[0] + ":" for ln in lines] == list(TAGS)
        fut = lines[5]
        assert fut.startswith(f"FUTURE OBJECTS: frame {r['future_frame']}:")
        for num in re.findall(r"-?\d+\.\d+", lines[5] + lines[6]):
            assert len(num.split(".")[1]) == 3
        assert ("[clamped to the last frame]" in lines[6]) == r["future_state_clamped"]
        assert ("[clamped to the last frame]" in lines[5]) == r["future_frame_clamped"]
    state_line = texts[0].split("\n")[6]
    q = recs[0]["future_state"]["joints"]
    assert f"gripper {q[7]:.3f} m" in state_line
    # Language varies between frames (several phrasings), but the tags and numbers do not.
    assert len({t.split("\n")[0].split(".")[0] for t in texts}) > 1
    assert "PLAN: " in texts[0] and "1) pick up the fish with the left arm." in texts[0]
    assert texts[10].split("\n")[4] == "SUBTASK: 1 of 4: pick up the fish with the left arm."
    assert texts[99].split("\n")[4].startswith("SUBTASK: ") and recs[99]["current_subtask"] is None


def test_rerun_is_byte_identical_and_seed_changes_only_phrasing(full_run: Any, tmp_path: Path) -> None:
    work, cfg, ep, _ = full_run
    path = work.stage_dir(ep, "cot") / "cot.parquet"
    before = path.read_bytes()
    run_stage("cot", ep, cfg, work, force=True)
    assert path.read_bytes() == before
    cfg2 = replace(cfg, cot=replace(cfg.cot, seed=7))
    copy = Workdir(tmp_path / "w")
    shutil.copytree(work.root, copy.root)
    run_stage("cot", ep, cfg2, copy, force=True)
    t1, r1 = read_cot(work, ep)
    t2, r2 = read_cot(copy, ep)
    assert t1.column("text").to_pylist() != t2.column("text").to_pylist()
    strip = [{k: v for k, v in r.items() if k not in ("scene", "feedback")} for r in r1]
    assert strip == [{k: v for k, v in r.items() if k not in ("scene", "feedback")} for r in r2]


def test_partial_scene_feedback_and_one_arm(tmp_path: Path) -> None:
    # No fish; a false "fish" detection in one early frame must not make it present.
    scripts = (Script("right", "pepper", 35, 70, CLOSED_PEPPER),)
    work, cfg, ep = make_episode(tmp_path, scripts, ("egg", "tomato", "pepper"), ghosts={5: ("fish",)},
                                 missed={2: ("pepper",)})
    stats = run_stage("cot", ep, cfg, work).stats
    table, recs = read_cot(work, ep)
    r = recs[0]
    assert (r["targets_present"], r["targets_missing"], r["feasibility"]) == (["pepper"], ["fish"], "partial")
    assert "fish" in r["feedback"] and "river food" in r["feedback"]
    assert [(s["subtask"], s["arm"], s["target"]) for s in r["plan"]] == [("pick", "right", "pepper"),
                                                                          ("place", "right", "pepper")]
    assert [o["label"] for o in r["future_objects"]] == ["pepper"]
    assert stats["feasibility"] == "partial" and stats["assignments"] == {"pepper": "right"}
    assert "FEEDBACK: " in table.column("text")[0].as_py()


def test_nothing_present_plans_no_grasp(tmp_path: Path) -> None:
    work, cfg, ep = make_episode(tmp_path, (), ("egg", "tomato"))
    run_stage("cot", ep, cfg, work)
    table, recs = read_cot(work, ep)
    for r in recs:
        assert r["feasibility"] == "none" and r["plan"] == [] and r["current_subtask"] is None
        assert r["future_objects"] == [] and r["targets_missing"] == ["fish", "pepper"]
    assert "grasp" in recs[0]["feedback"] and "fish" in recs[0]["feedback"]
    lines = table.column("text")[0].as_py().split("\n")
    assert "grasp" in lines[3] or "nothing" in lines[3].lower() or "No subtask" in lines[3]


def test_ungrasped_target_falls_back_to_the_arm_on_its_side(tmp_path: Path) -> None:
    # Only the fish (left) is grasped; the pepper (y < 0) is present but never grasped.
    scripts = (Script("left", "fish", 30, 60, CLOSED_FISH),)
    work, cfg, ep = make_episode(tmp_path, scripts, ("fish", "pepper", "egg"))
    stats = run_stage("cot", ep, cfg, work).stats
    _, recs = read_cot(work, ep)
    assert stats["assignments"] == {"fish": "left", "pepper": "right"} and stats["arm_fallbacks"] == 1
    assert [(s["subtask"], s["target"]) for s in recs[0]["plan"]] == [
        ("pick", "fish"), ("place", "fish"), ("pick", "pepper"), ("place", "pepper")]
    assert recs[99]["current_subtask"]["target"] == "pepper"


def test_grasp_by_the_other_arm_is_assigned_to_it(tmp_path: Path) -> None:
    # The right arm reaches across for the fish: the grasp, not the side, decides.
    scripts = (Script("right", "fish", 30, 60, CLOSED_FISH),)
    work, cfg, ep = make_episode(tmp_path, scripts, ("fish", "egg"))
    stats = run_stage("cot", ep, cfg, work).stats
    assert stats["assignments"] == {"fish": "right"} and stats["arm_fallbacks"] == 0


def test_cli_verb_runs_the_stage(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from annotator.cli import app

    work, cfg, ep = make_episode(tmp_path, FULL, ("fish", "pepper"))
    res = CliRunner().invoke(app, ["cot", "--work", str(work.root)])
    assert res.exit_code == 0, res.output
    assert f"cot {ep}: done frames=100 clamped=30 generator=template" in res.output
    assert (work.stage_dir(ep, "cot") / "DONE.json").is_file()
    res = CliRunner().invoke(app, ["cot", "--work", str(work.root)])
    assert "current, skipped" in res.output


def test_inconsistent_inputs_are_one_line_errors(tmp_path: Path) -> None:
    from annotator.errors import SchemaError, WorkdirError

    work, cfg, ep = make_episode(tmp_path, FULL, ("fish", "pepper"), n=40)
    path = work.stage_dir(ep, "graph") / "graph.parquet"
    graph = pq.read_table(path)
    shuffled = graph.set_column(0, "frame_index", pa.array(list(range(1, 41)), pa.int64()))
    pq.write_table(shuffled, path)
    with pytest.raises(SchemaError, match=r"graph\.parquet: frame_index is not 0\.\.N-1"):
        run_stage("cot", ep, cfg, work)
    (work.stage_dir(ep, "graph") / "DONE.json").unlink()
    with pytest.raises(WorkdirError, match="annotate graph --work"):
        run_stage("cot", ep, cfg, work)


def test_config_errors_name_the_key(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"\[cot\] gripper_joints: joint 'nope'"):
        work, cfg, ep = make_episode(tmp_path, (), ("egg",), gripper_joints=["nope", "right_finger_joint"])
        run_stage("cot", ep, cfg, work)
    with pytest.raises(ConfigError, match=r"gripper_closed_below_m"):
        write_pipeline(tmp_path / "b", gripper_closed_below_m=0.05)


# ----------------------------------------------------------------------------------------------- pure parts


@settings(max_examples=200, deadline=None)
@given(t=st.integers(0, 2000), dt=st.integers(1, 100), n=st.integers(1, 2000))
def test_future_frames_formula(t: int, dt: int, n: int) -> None:
    t1, c1, t2, c2 = future_frames(t, dt, n)
    assert t1 == min((t // dt) * dt + dt, n - 1) and t2 == min(t + dt, n - 1)
    assert c1 == ((t // dt) * dt + dt > n - 1) and c2 == (t + dt > n - 1)
    if not c1:
        assert t1 % dt == 0 and t < t1 <= t + dt


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(0.0, 0.04), min_size=1, max_size=60))
def test_gripper_intervals_hysteresis(values: list[float]) -> None:
    f = np.asarray(values)
    ivs = gripper_intervals(f, 0.036, 0.038)
    prev_end = -1
    for c, o in ivs:
        assert c > prev_end and f[c] < 0.036
        assert o is None or (o > c and f[o] > 0.038 and np.all(f[c:o] <= 0.038))
        prev_end = o if o is not None else len(f)
    # Each closing below the low level after an opening above the high level is one interval.
    closings, state = 0, f[0] < 0.036
    for v in f:
        if not state and v < 0.036:
            closings, state = closings + 1, True
        elif state and v > 0.038:
            state = False
    assert len(ivs) == closings


# ----------------------------------------------------------------------------------------------- simulated


VARIANTS = [(task, v) for task in ("food_preparation", "outfit_selection") for v in (1, 2, 3)]


@pytest.mark.parametrize(("task", "variant"), VARIANTS)
def test_simulated_feasibility_feedback_and_arms(staged_work: Any, task: str, variant: int) -> None:
    work_path = staged_work("graph", task=task, variant=variant)
    work = Workdir(work_path)
    (ep,) = work.episodes()
    cfg = load_pipeline(ROOT / "pipelines" / f"sim_{task}.toml")
    stats = run_stage("cot", ep, cfg, work).stats
    meta = json.loads((work.stage_dir(ep, "ingest") / "metadata.json").read_text())["sim"]
    targets = [t.label for t in cfg.cot.targets]
    truth_present = [t for t in targets if t in meta["objects_present"]]
    truth_missing = [t for t in targets if t not in meta["objects_present"]]
    table, recs = read_cot(work, ep)
    v = validator()
    graph = pq.read_table(work.stage_dir(ep, "graph") / "graph.parquet")
    state = pq.read_table(work.stage_dir(ep, "align") / "frames.parquet", columns=["state"]).column("state")
    for t, r in enumerate(recs):
        v.validate(r)
        assert r["targets_present"] == truth_present and r["targets_missing"] == truth_missing
        best = best_detections(graph, r["future_frame"])
        for o in r["future_objects"]:
            d = best.get(o["label"])
            exp_pos = d["point_base"] if d and d["valid"] else None
            assert o["position"] == exp_pos and o["bbox"] == (d["bbox"] if d else None), t
        exp_state = [None if x != x else x for x in state[r["future_state_frame"]].as_py()]
        assert r["future_state"]["joints"] == exp_state
        labels = graph.column("node_labels")[r["future_state_frame"]].as_py()
        pos = graph.column("node_positions")[r["future_state_frame"]].as_py()
        for e in r["future_state"]["end_effectors"]:
            assert e["position"] == pos[labels.index(e["name"])]
    feas = "full" if not truth_missing else ("partial" if truth_present else "none")
    assert recs[0]["feasibility"] == feas
    for m in truth_missing:
        assert m in recs[0]["feedback"]
    if feas == "none":
        assert recs[0]["plan"] == [] and "grasp" in recs[0]["feedback"]
    else:  # the teleoperator finished: the subtasks run from the first to none left
        assert recs[0]["current_subtask"]["index"] == 0 and recs[-1]["current_subtask"] is None
        idx = [len(r["plan"]) if r["current_subtask"] is None else r["current_subtask"]["index"] for r in recs]
        assert idx == sorted(idx)
    assert stats["assignments"] == {k: meta["assignments"][k] for k in truth_present}


@pytest.mark.parametrize(("task", "variant"), [("food_preparation", 2), ("outfit_selection", 1)])
def test_simulated_with_a_noisy_detector(staged_work: Any, tmp_path: Path, task: str, variant: int) -> None:
    """The same episodes with 20 % of the detections dropped, jittered boxes and a false box of a missing
    (or present) target in one early frame: feasibility and arms do not change."""
    work = Workdir(tmp_path / "w")
    shutil.copytree(staged_work("graph", task=task, variant=variant), work.root)
    (ep,) = work.episodes()
    cfg = load_pipeline(ROOT / "pipelines" / f"sim_{task}.toml")
    meta = json.loads((work.stage_dir(ep, "ingest") / "metadata.json").read_text())["sim"]
    path = work.stage_dir(ep, "graph") / "graph.parquet"
    graph = pq.read_table(path)
    rows = graph.to_pylist()
    rng = np.random.default_rng(3)
    targets = [t.label for t in cfg.cot.targets]
    ghost = next((t for t in targets if t not in meta["objects_present"]), targets[0])
    for t, row in enumerate(rows):
        dets = [d for d in row["detections"] if rng.random() > 0.2]
        for d in dets:
            d["bbox"] = [float(np.float32(v + rng.normal(0, 2.0))) for v in d["bbox"]]
        if t == 4:
            dets.append({**row["detections"][0], "label": ghost, "score": 0.3})
        row["detections"] = dets
    pq.write_table(pa.Table.from_pylist(rows, schema=graph.schema), path)
    stats = run_stage("cot", ep, cfg, work, force=True).stats
    present = [t for t in targets if t in meta["objects_present"]]
    assert stats["targets_present"] == present
    assert stats["targets_missing"] == [t for t in targets if t not in meta["objects_present"]]
    assert stats["assignments"] == {k: meta["assignments"][k] for k in present}
