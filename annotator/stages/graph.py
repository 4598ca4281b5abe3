"""The graph stage: a thin adapter from the work folder to ``perception/`` (like ``stages/cot.py``).

Reads ``align/frames.parquet`` and the ingest stage's images, camera_info.json, tf_static.json and
metadata.json of one episode (``perception.inputs.load_graph_inputs``), builds the per-frame
Pose-Object Graph (``perception.posegraph.build_graphs``) and runs the calibration check
(``perception.calibration``); writes ``graph/graph.parquet`` (schema ``graph``) and
``graph/calibration.json``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from annotator import artifacts
from annotator.config import PipelineConfig
from annotator.errors import GeometryError
from annotator.workdir import Workdir, atomic_write_bytes, dumps_json

# The calibration check of the graph stage looks at about this many evenly spaced frames (a median
# over them flags a wrong extrinsic as well as all frames would, at a third of the cost for 6 s at
# 30 Hz); `annotate calibrate` looks at every frame.
CALIBRATION_FRAMES = 60


def run(episode: str, cfg: PipelineConfig, work: Workdir) -> dict[str, Any]:
    import pyarrow as pa

    from annotator.perception.calibration import calibration_check
    from annotator.perception.detectors import make_detector
    from annotator.perception.inputs import load_graph_inputs
    from annotator.perception.posegraph import build_graphs

    inp = load_graph_inputs(episode, cfg, work)
    detector = make_detector(cfg, inp.metadata, episode, str(inp.ingest_dir / artifacts.METADATA_FILE))
    cols, stats = build_graphs(inp, cfg, detector)
    if stats["frames_with_depth"] and stats["frames_zero_depth"] == stats["frames_with_depth"]:
        cam = cfg.graph.camera
        raise GeometryError(
            f"{artifacts.stream_path(work, episode, f'{cam}.depth')}: every depth image of camera '{cam}' (topic "
            f"{cfg.cameras[cam].depth}) is all zero (no return); check the depth topic and [cameras.{cam}] "
            f"depth_scale, or re-record"
        )
    meta = {"camera": cfg.graph.camera, "detector": cfg.graph.detector, "depth_mode": cfg.graph.depth,
            "base_frame": cfg.robot.base_frame, "robot_nodes": len(inp.layout.links),
            "end_effectors": list(cfg.robot.end_effectors), "classes": list(cfg.graph.classes)}
    sch = artifacts.graph_schema(meta)
    table = pa.table({f.name: pa.array(cols[f.name], type=f.type) for f in sch}, schema=sch)
    calib = calibration_check(inp, cfg, detections=cols["detections"], max_frames=CALIBRATION_FRAMES)
    if inp.camera_missing:
        stats["cameras_without_pose"] = sorted(inp.camera_missing)
    stats["calibration_px_median"] = {k: v["median_px"] for k, v in calib.per_effector.items()}
    with work.stage_output(episode, "graph") as tmp:
        artifacts.write_table(tmp / artifacts.GRAPH_FILE, table)
        atomic_write_bytes(tmp / artifacts.CALIBRATION_FILE, dumps_json(calib.to_dict()))
    return _jsonable(stats)


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    if isinstance(obj, np.integer | np.floating):
        return _jsonable(obj.item())
    return obj
