"""A small synthetic work folder with the documented shapes (docs/ARCHITECTURE.md, "The work folder").

Writes ingest (streams with real JPEG bytes and 16UC1 depth, camera_info, tf_static, metadata),
align (frames.parquet), graph (graph.parquet) and cot (cot.parquet) for a few short episodes, with
DONE markers, so the shard stage, validate and training can be tested without the simulator.
The motion is a smooth, seeded function of time; the commands lead the state by one frame.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from annotator import schemas
from annotator.config import PipelineConfig, load_pipeline
from annotator.workdir import Workdir, atomic_write_json

CAMERAS = ("head", "left_wrist", "right_wrist")
JOINTS = (
    "left_joint1",
    "left_joint2",
    "left_finger_joint",
    "right_joint1",
    "right_joint2",
    "right_finger_joint",
)
OBJECTS = ("fish", "pepper", "egg", "plate")
INSTRUCTION = "I want to eat spicy river food."

def stub_urdf(joints: tuple[str, ...] | list[str], end_effectors: tuple[str, ...] = ("left_tcp", "right_tcp"),
              name: str = "synthetic_bimanual", links: tuple[str, ...] = ()) -> str:
    """A URDF that names what a pipeline names (the loader checks them): per arm (the joints that
    start with its end effector's prefix; the first arm also gets those of no arm) a chain of revolute
    joints, fingers prismatic, then the end effector on a fixed joint; ``links`` fixed on the base.
    Never used for FK by the synthetic tests."""
    parts = ['<?xml version="1.0"?>', f'<robot name="{name}">', '  <link name="base_link"/>']
    for link in links:
        parts += [f'  <link name="{link}"/>',
                  f'  <joint name="{link}_fixed" type="fixed"><parent link="base_link"/><child link="{link}"/></joint>']
    arms = [ee.split("_", 1)[0] for ee in end_effectors]
    for k, ee in enumerate(end_effectors):
        arm = arms[k]
        parent = "base_link"
        mine = [j for j in joints if j.startswith(arm + "_")
                or (k == 0 and not any(j.startswith(a + "_") for a in arms))]
        for j in mine:
            kind = "prismatic" if "finger" in j or "gripper" in j else "revolute"
            parts += [f'  <link name="{j}_link"/>',
                      f'  <joint name="{j}" type="{kind}"><parent link="{parent}"/><child link="{j}_link"/>'
                      '<axis xyz="0 0 1"/><limit lower="0" upper="0.04" effort="1" velocity="1"/></joint>']
            parent = f"{j}_link"
        parts += [f'  <link name="{ee}"/>',
                  f'  <joint name="{ee}_fixed" type="fixed"><parent link="{parent}"/><child link="{ee}"/></joint>']
    return "\n".join([*parts, "</robot>", ""])


URDF = stub_urdf(JOINTS)


def pipeline_toml(urdf: Path, action_horizon: int = 8, row_group_rows: int = 16, depth: bool = True) -> str:
    cams = []
    for c in CAMERAS:
        cams.append(f"""
[cameras.{c}]
rgb = "/{c}/color/image_raw/compressed"
{f'depth = "/{c}/depth/image_raw"' if depth else ""}
info = "/{c}/color/camera_info"
frame = "{c}_camera_optical_frame"
""")
    joints = ", ".join(f'"{j}"' for j in JOINTS)
    return f"""name = "synthetic"
[robot]
urdf = "{urdf}"
base_frame = "base_link"
joints = [{joints}]
end_effectors = ["left_tcp", "right_tcp"]
{"".join(cams)}
[streams]
joint_state = "/joint_states"
joint_command = "/joint_commands"

[cot]
instruction = "{INSTRUCTION}"
delta_t = 30

[shard]
action_horizon = {action_horizon}
row_group_rows = {row_group_rows}
val_fraction = 0.25
"""


@dataclass(frozen=True)
class Synthetic:
    work: Workdir
    cfg: PipelineConfig
    episodes: list[str]
    # ground truth per episode: the state [F, J] and command [F, J] of every align frame
    state: dict[str, np.ndarray]
    command: dict[str, np.ndarray]
    stamps: dict[str, np.ndarray]
    dropped: dict[str, dict[str, list[int]]]


def _jpeg(frame: int, cam: int, w: int, h: int) -> bytes:
    yy, xx = np.mgrid[0:h, 0:w]
    img = np.stack([(xx * 4 + frame * 3) % 256, (yy * 4 + cam * 80) % 256, ((xx + yy) * 2 + frame) % 256], -1)
    ok, buf = cv2.imencode(".jpg", img.astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert ok
    return bytes(buf)


def _table(name: str, rows: dict[str, list[object]]) -> pa.Table:
    if name == "ingest_image":  # payloads stored in the table; the index columns of ingest_image v2
        sizes = [len(d) if isinstance(d, bytes) else 0 for d in rows["data"]]
        rows = {"log_seq": [0] * len(sizes), "size": list(sizes), **rows}
    return pa.table(rows, schema=schemas.schema(name))


def make_work(
    root: Path,
    n_episodes: int = 3,
    frames: int = 40,
    width: int = 64,
    height: int = 48,
    action_horizon: int = 8,
    row_group_rows: int = 16,
    seed: int = 0,
    depth: bool = True,
) -> Synthetic:
    root.mkdir(parents=True, exist_ok=True)
    urdf = root / "robot.urdf"
    urdf.write_text(URDF)
    toml = root / "synthetic.toml"
    toml.write_text(pipeline_toml(urdf, action_horizon, row_group_rows, depth))
    cfg = load_pipeline(toml)
    work = Workdir(root / "work")
    work.save_pipeline(cfg)
    J = len(JOINTS)
    truth_state, truth_cmd, truth_stamps, truth_dropped = {}, {}, {}, {}
    episodes = []
    for e in range(n_episodes):
        ep = f"episode_{e:03d}"
        episodes.append(ep)
        rng = np.random.default_rng(seed * 1000 + e)
        phase = rng.uniform(0, np.pi, J)
        t = np.arange(frames + 1) / 30.0
        traj = 0.5 * np.sin(1.5 * t[:, None] + phase[None, :]) + 0.1 * e
        state = traj[:frames]
        command = traj[1 : frames + 1]
        stamps = 1_700_000_000_000_000_000 + e * 10**10 + np.rint(t[:frames] * 1e9).astype(np.int64)
        dropped = {"left_wrist": [5, 17], "right_wrist": [frames - 3]}
        truth_state[ep], truth_cmd[ep], truth_stamps[ep], truth_dropped[ep] = state, command, stamps, dropped

        ing = work.stage_dir(ep, "ingest")
        (ing / "streams").mkdir(parents=True, exist_ok=True)
        rows_of: dict[str, list[int | None]] = {}
        for ci, cam in enumerate(CAMERAS):
            keep = [f for f in range(frames) if f not in dropped.get(cam, [])]
            n = len(keep)
            st = [int(stamps[f]) + 1000 * ci for f in keep]
            rgb = {
                "stamp_ns": st,
                "log_time_ns": [s + 5_000_000 for s in st],
                "frame_id": [f"{cam}_camera_optical_frame"] * n,
                "encoding": ["jpeg"] * n,
                "width": [width] * n,
                "height": [height] * n,
                "step": [0] * n,
                "data": [_jpeg(f, ci, width, height) for f in keep],
            }
            pq.write_table(
                _table("ingest_image", rgb), ing / "streams" / f"{cam}.rgb.parquet", row_group_size=7
            )
            if depth:
                dd = [
                    (
                        np.full((height, width), 500 + 10 * f + ci, dtype=np.uint16)
                        + np.arange(width, dtype=np.uint16)[None, :]
                    ).tobytes()
                    for f in keep
                ]
                d = {**rgb, "encoding": ["16UC1"] * n, "step": [2 * width] * n, "data": dd}
                pq.write_table(
                    _table("ingest_image", d), ing / "streams" / f"{cam}.depth.parquet", row_group_size=7
                )
            rows_of[cam] = [keep.index(f) if f in keep else None for f in range(frames)]
        K = [50.0, 0.0, width / 2, 0.0, 50.0, height / 2, 0.0, 0.0, 1.0]
        atomic_write_json(
            ing / "camera_info.json",
            {
                c: {
                    "width": width,
                    "height": height,
                    "K": K,
                    "D": [0.0] * 5,
                    "distortion_model": "plumb_bob",
                    "frame_id": f"{c}_camera_optical_frame",
                    "source": "synthetic",
                }
                for c in CAMERAS
            },
        )
        atomic_write_json(
            ing / "tf_static.json",
            [
                {
                    "parent": "base_link",
                    "child": "head_camera_optical_frame",
                    "translation": [0.1, 0.0, 1.2],
                    "rotation_xyzw": [-0.5, 0.5, -0.5, 0.5],
                },
                {
                    "parent": "left_hand",
                    "child": "left_wrist_camera_optical_frame",
                    "translation": [0.05, 0.0, 0.0],
                    "rotation_xyzw": [0.0, 0.0, 0.0, 1.0],
                },
                {
                    "parent": "right_hand",
                    "child": "right_wrist_camera_optical_frame",
                    "translation": [0.05, 0.0, 0.0],
                    "rotation_xyzw": [0.0, 0.0, 0.0, 1.0],
                },
            ],
        )
        sim = {"task": "food_preparation", "variant": 1 + e % 3, "instruction": INSTRUCTION, "seed": e}
        atomic_write_json(
            ing / "metadata.json",
            {"episode": ep, "source_log": f"/logs/{ep}.mcap", "format": "mcap", "topics": {}, "sim": sim},
        )
        work.mark_done(ep, "ingest", "synthetic", "synthetic", {"frames": frames})

        # align
        al = work.stage_dir(ep, "align")
        al.mkdir(parents=True, exist_ok=True)
        cols: dict[str, object] = {
            "frame_index": pa.array(np.arange(frames, dtype=np.int64)),
            "stamp_ns": pa.array(stamps),
        }
        for ci, cam in enumerate(CAMERAS):
            streams = [f"{cam}.rgb"] + ([f"{cam}.depth"] if depth else [])
            for s in streams:
                r = rows_of[cam]
                cols[f"{s}.row"] = pa.array(r, type=pa.int64())
                cols[f"{s}.stamp_ns"] = pa.array(
                    [int(stamps[f]) + 1000 * ci if v is not None else None for f, v in enumerate(r)],
                    type=pa.int64(),
                )
                cols[f"{s}.dt_ns"] = pa.array(
                    [1000 * ci if v is not None else None for v in r], type=pa.int64()
                )
                cols[f"{s}.valid"] = pa.array([v is not None for v in r])
        cols["state"] = pa.array(state.tolist(), type=pa.list_(pa.float64()))
        cols["state.valid"] = pa.array([True] * frames)
        cols["state.gap_ns"] = pa.array([6_666_666] * frames, type=pa.int64())
        cols["command"] = pa.array(command.tolist(), type=pa.list_(pa.float64()))
        cols["command.valid"] = pa.array([True] * frames)
        cols["command.stamp_ns"] = pa.array(stamps)
        cols["valid"] = pa.array([all(rows_of[c][f] is not None for c in CAMERAS) for f in range(frames)])
        pq.write_table(pa.table(cols), al / "frames.parquet")
        work.mark_done(ep, "align", "synthetic", work.marker_hash(ep, "ingest"), {"frames": frames})

        # graph: 2 arms x (2 joints + ee), then objects
        gr = work.stage_dir(ep, "graph")
        gr.mkdir(parents=True, exist_ok=True)
        obj_pos = rng.uniform([0.3, -0.3, 0.75], [0.6, 0.3, 0.8], (len(OBJECTS), 3))
        rows = []
        for f in range(frames):
            nodes, types, labels = [], [], []
            for a, arm in enumerate(("left", "right")):
                for j in range(2):
                    nodes.append([0.1 * j, (0.2 if a == 0 else -0.2), 0.9 + 0.1 * state[f, a * 3 + j]])
                    types.append("joint")
                    labels.append(f"{arm}_joint{j + 1}")
                nodes.append(
                    [0.4 + 0.1 * state[f, a * 3], (0.2 if a == 0 else -0.2), 0.9 + 0.1 * state[f, a * 3 + 1]]
                )
                types.append("end_effector")
                labels.append(f"{arm}_tcp")
            n_obj = len(OBJECTS) - (1 if f % 10 == 9 else 0)  # a missed detection now and then
            dets = []
            for o in range(n_obj):
                nodes.append(obj_pos[o].tolist())
                types.append("object")
                labels.append(OBJECTS[o])
                dets.append(
                    {
                        "label": OBJECTS[o],
                        "score": 0.9,
                        "bbox": [1.0, 2.0, 10.0, 12.0],
                        "depth_m": 0.8,
                        "point_cam": [0.0, 0.0, 0.8],
                        "point_base": obj_pos[o].tolist(),
                        "valid": True,
                        "reason": "",
                        "node": 6 + o,
                        "method": "centroid",
                    }
                )
            ees = [2, 5]
            edges = [[e_, 6 + o] for e_ in ees for o in range(n_obj)] + [[0, 1], [1, 2], [3, 4], [4, 5]]
            poses = [{"camera": c, "T_base_cam": np.eye(4).reshape(-1).tolist()} for c in CAMERAS]
            rows.append(
                {
                    "frame_index": f,
                    "stamp_ns": int(stamps[f]),
                    "image_valid": True,
                    "node_positions": nodes,
                    "node_types": types,
                    "node_labels": labels,
                    "node_valid": [True] * len(nodes),
                    "node_reason": [""] * len(nodes),
                    "edge_index": edges,
                    "detections": dets,
                    "camera_poses": poses,
                }
            )
        gschema = schemas.schema("graph")
        pq.write_table(pa.Table.from_pylist(rows, schema=gschema), gr / "graph.parquet")
        work.mark_done(ep, "graph", "synthetic", work.marker_hash(ep, "align"), {"frames": frames})

        # cot: a short text that depends on the variant and the phase of the episode
        co = work.stage_dir(ep, "cot")
        co.mkdir(parents=True, exist_ok=True)
        present = [o for o in OBJECTS[: 4 - sim["variant"] + 1]]
        texts, jsons = [], []
        for f in range(frames):
            step = "pick fish" if f < frames // 2 else "place fish"
            rec = {"objects": present, "step": step, "frame": f}
            texts.append(f"I see {', '.join(present)}. Now: {step}.")
            jsons.append(json.dumps(rec, sort_keys=True))
        pq.write_table(
            pa.table(
                {
                    "frame_index": pa.array(np.arange(frames, dtype=np.int64)),
                    "text": texts,
                    "json": jsons,
                    "clamped": [False] * frames,
                    "generator": ["template"] * frames,
                },
                schema=schemas.schema("cot"),
            ),
            co / "cot.parquet",
        )
        work.mark_done(ep, "cot", "synthetic", work.marker_hash(ep, "graph"), {"frames": frames})
    return Synthetic(work, cfg, episodes, truth_state, truth_cmd, truth_stamps, truth_dropped)
