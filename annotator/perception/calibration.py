"""Calibration self-check: project each end effector into the graph camera's image with K and
``T_base_cam`` (tf_static mount composed with FK) and measure the pixel distance to where the image
shows the gripper.

Where the gripper is seen:
- simulated logs: the instance segmentation ids the episode metadata labels ``left_gripper`` /
  ``right_gripper`` (an end effector is paired with the label that shares its side word);
- real logs: detections of the configured detector labelled with the end effector's link name,
  ``<side>_gripper`` or ``gripper`` (the nearest box centre).

Where the gripper is seen: the centroid of its silhouette (segmentation) or the centre of its box
(detections). The TCP sits between the fingertips, so the silhouette centroid (dominated by the hand)
is a few pixels off it even when all is right: the flag threshold is ``FLAG_FRACTION_SEGMENTATION`` of
the image diagonal for silhouettes, ``FLAG_FRACTION`` for detections (a gripper detector's box is
expected to be centred on the fingertips). A wrong extrinsic or URDF shows up as a jump of the median
and a consistent mean offset direction.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from annotator import artifacts
from annotator.config import PipelineConfig
from annotator.geometry import invert_transform, transform_points
from annotator.perception.backprojection import mask_nonzero, project

# A median distance above this fraction of the image diagonal is flagged "CHECK".
FLAG_FRACTION = 0.03
FLAG_FRACTION_SEGMENTATION = 0.08
SIDES = ("left", "right")


@dataclass
class CalibrationReport:
    episode: str
    camera: str
    image_size: tuple[int, int]
    # Per end effector: frames, median_px, p95_px, mean_offset_px [du, dv] (seen − projected), source.
    per_effector: dict[str, dict[str, Any]] = field(default_factory=dict)
    threshold_px: float = 0.0

    @property
    def ok(self) -> bool:
        return all(v["frames"] == 0 or v["median_px"] <= self.threshold_px for v in self.per_effector.values())

    def to_dict(self) -> dict[str, Any]:
        return {"episode": self.episode, "camera": self.camera, "image_size": list(self.image_size),
                "threshold_px": round(self.threshold_px, 3), "ok": self.ok, "per_effector": self.per_effector}

    def render(self) -> str:
        w, h = self.image_size
        lines = [f"calibration {self.episode}: camera '{self.camera}' {w}x{h}, end effector projected with K and "
                 f"T_base_cam vs the gripper seen in the image"]
        for ee, v in self.per_effector.items():
            if v["frames"] == 0:
                lines.append(f"  {ee}: no frames with the gripper seen ({v['source']})")
                continue
            verdict = "OK" if v["median_px"] <= self.threshold_px else "CHECK extrinsics / URDF"
            du, dv = v["mean_offset_px"]
            lines.append(f"  {ee}: {v['frames']} frames, median {v['median_px']:.1f} px, p95 {v['p95_px']:.1f} px, "
                         f"mean offset ({du:+.1f}, {dv:+.1f}) px [{v['source']}]  {verdict}")
        lines.append(f"  flagged above {self.threshold_px:.1f} px (a fraction of the image diagonal)")
        return "\n".join(lines)


def _side(name: str) -> str | None:
    low = name.lower()
    hits = [s for s in SIDES if s in low]
    return hits[0] if len(hits) == 1 else None


def gripper_pixel(mask: np.ndarray) -> np.ndarray | None:
    """The silhouette's centroid (K coordinates), or None when it is empty."""
    rows, cols = mask_nonzero(mask)
    if rows.size == 0:
        return None
    return np.array([cols.mean(), rows.mean()], dtype=np.float64)


def _gripper_pixel_of_ids(seg: np.ndarray, ids: list[int]) -> np.ndarray | None:
    """``gripper_pixel(np.isin(seg, ids))`` without a full-image mask (the same pixels, in the same order)."""
    from annotator.perception.detectors import id_pixels

    groups = list(id_pixels(seg, ids).values())
    if not groups:
        return None
    pix = groups[0] if len(groups) == 1 else np.sort(np.concatenate(groups))
    w = seg.shape[1]
    rows = pix // w
    return np.array([(pix - rows * w).mean(), rows.mean()], dtype=np.float64)


def calibration_check(inp: Any, cfg: PipelineConfig, detections: list[list[dict[str, Any]]] | None = None,
                      max_frames: int = 0) -> CalibrationReport:
    """The check over an episode's frames (``inp``: ``perception.inputs.GraphInputs``)."""
    from annotator.perception.detectors import segmentation_labels
    from annotator.perception.inputs import frame_images

    cam = cfg.graph.camera
    K = inp.K[cam]
    T_all = inp.camera_T[cam]
    lay = inp.layout
    labels = segmentation_labels(inp.metadata)
    sim_ids: dict[str, list[int]] = {}
    for ee in cfg.robot.end_effectors:
        side = _side(ee)
        use = cfg.graph.detector == "sim" and side is not None
        sim_ids[ee] = [i for i, lab in labels.items() if use and lab == f"{side}_gripper"]
    images = frame_images(inp, cfg, cam)
    n = len(inp.frame_index)
    step = max(1, n // max_frames) if max_frames else 1
    dists: dict[str, list[float]] = {ee: [] for ee in cfg.robot.end_effectors}
    offsets: dict[str, list[np.ndarray]] = {ee: [] for ee in cfg.robot.end_effectors}
    w, h = inp.sizes.get(cam, (0, 0))
    for f in range(0, n, step):
        T = T_all[f]
        if not (np.isfinite(T).all() and inp.state_valid[f]):
            continue
        T_cam_base = invert_transform(T)
        seg = None
        imgs = None
        for e, ee in enumerate(cfg.robot.end_effectors):
            node = lay.end_effector_nodes[e]
            pts = transform_points(T_cam_base, inp.robot_positions[f, [node]])
            if pts[0, 2] <= 0:
                continue
            uv = project(pts, K)[0]
            seen = None
            if sim_ids[ee]:
                if imgs is None:
                    imgs = images(f)
                if imgs.segmentation is None:
                    continue
                if seg is None:
                    seg = imgs.segmentation()
                    h, w = seg.shape
                seen = _gripper_pixel_of_ids(seg, sim_ids[ee])
            elif detections is not None:
                seen = _detected_gripper(detections[f], ee, uv)
            if seen is None:
                continue
            off = seen - uv
            dists[ee].append(float(np.linalg.norm(off)))
            offsets[ee].append(off)
    diag = math.hypot(w, h) if w and h else 0.0
    frac = FLAG_FRACTION_SEGMENTATION if any(sim_ids.values()) else FLAG_FRACTION
    report = CalibrationReport(inp.episode, cam, (int(w), int(h)), threshold_px=max(frac * diag, 2.0))
    for ee in cfg.robot.end_effectors:
        d = np.asarray(dists[ee])
        src = "segmentation" if sim_ids[ee] else "detections"
        if d.size == 0:
            report.per_effector[ee] = {"frames": 0, "median_px": 0.0, "p95_px": 0.0, "mean_offset_px": [0.0, 0.0],
                                       "source": src}
            continue
        mo = np.mean(offsets[ee], axis=0)
        report.per_effector[ee] = {"frames": int(d.size), "median_px": round(float(np.median(d)), 3),
                                   "p95_px": round(float(np.percentile(d, 95)), 3),
                                   "mean_offset_px": [round(float(mo[0]), 3), round(float(mo[1]), 3)],
                                   "source": src}
    return report


def _detected_gripper(dets: list[dict[str, Any]], ee: str, uv: np.ndarray) -> np.ndarray | None:
    side = _side(ee)
    names = {ee, "gripper"} | ({f"{side}_gripper"} if side else set())
    centres = [np.array([(d["bbox"][0] + d["bbox"][2]) / 2 - 0.5, (d["bbox"][1] + d["bbox"][3]) / 2 - 0.5])
               for d in dets if d["label"] in names]
    if not centres:
        return None
    return min(centres, key=lambda c: float(np.linalg.norm(c - uv)))


def calibration_report(work: Any, cfg: PipelineConfig, episode: str) -> CalibrationReport:
    """``annotate calibrate``: the check on one episode's align and ingest outputs (no graph needed)."""
    from annotator.perception.detectors import DetectorInput, make_detector
    from annotator.perception.inputs import frame_images, load_graph_inputs

    inp = load_graph_inputs(episode, cfg, work)
    dets = None
    if cfg.graph.detector != "sim":
        # The gripper labels join the classes so that the detector keeps (and YOLO-World prompts) them.
        names = ["gripper", *cfg.robot.end_effectors, *(f"{s}_gripper" for s in SIDES)]
        classes = tuple(dict.fromkeys([*cfg.graph.classes, *names]))
        cfg = dataclasses.replace(cfg, graph=dataclasses.replace(cfg.graph, classes=classes))
        detector = make_detector(cfg, inp.metadata, episode, str(inp.ingest_dir / artifacts.METADATA_FILE))
        images = frame_images(inp, cfg, cfg.graph.camera)
        dets = []
        for f in range(len(inp.frame_index)):
            im = images(f)
            found = detector.detect(DetectorInput(episode, cfg.graph.camera, int(inp.frame_index[f]), im.stamp_ns,
                                                  im.width, im.height, im.rgb, im.segmentation))
            dets.append([{"label": d.label, "bbox": list(d.bbox)} for d in found if d.score >= cfg.graph.min_score])
    return calibration_check(inp, cfg, detections=dets)
