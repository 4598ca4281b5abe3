"""Graph v2 (issue 16): causal temporal fusion of object nodes, the box filter and the noise model,
on simulated episodes against the simulator's ground truth, and on the tracker alone."""

from __future__ import annotations

import dataclasses
import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from annotator.config import DetectorNoiseConfig, PipelineConfig, load_pipeline, pipeline_from_dict
from annotator.errors import ConfigError
from annotator.perception.boxes import filter_detections
from annotator.perception.detectors import Detection, DetectorInput, SimDetector, make_detector
from annotator.perception.evaluation import evaluate_objects, true_object_centres
from annotator.perception.inputs import GraphInputs, load_graph_inputs
from annotator.perception.posegraph import build_graphs
from annotator.perception.tracking import Measurement, Tracker
from annotator.stages.runner import run_stage
from annotator.workdir import Workdir
from tests.conftest import pipeline_for

JITTER = DetectorNoiseConfig(box_jitter_px=3.0, seed=1)


def _cfg(**graph: Any) -> PipelineConfig:
    cfg = load_pipeline(pipeline_for("food_preparation"))
    return dataclasses.replace(cfg, graph=dataclasses.replace(cfg.graph, **graph)) if graph else cfg


@pytest.fixture(scope="module")
def episode(staged_work: Callable[..., Path], tmp_path_factory: pytest.TempPathFactory) -> tuple[Workdir, str]:
    dest = tmp_path_factory.mktemp("tracking") / "w"
    shutil.copytree(staged_work("align"), dest)
    work = Workdir(dest)
    (ep,) = work.episodes()
    return work, ep


def _build(work: Workdir, ep: str, cfg: PipelineConfig, wrap: Callable[[Any], Any] | None = None,
           inp: GraphInputs | None = None) -> tuple[dict[str, list[Any]], dict[str, Any]]:
    inp = inp or load_graph_inputs(ep, cfg, work)
    det = make_detector(cfg, inp.metadata, ep)
    return build_graphs(inp, cfg, wrap(det) if wrap else det)


def _objects(cols: dict[str, list[Any]], f: int, label: str | None = None) -> list[int]:
    return [k for k, t in enumerate(cols["node_types"][f])
            if t == "object" and (label is None or cols["node_labels"][f][k] == label)]


class _Edit:
    """A detector wrapper that edits what the sim detector reports, frame by frame."""

    def __init__(self, inner: Any, edit: Callable[[int, list[Detection]], list[Detection]]) -> None:
        self.inner, self.edit, self.name = inner, edit, inner.name

    def detect(self, image: DetectorInput) -> list[Detection]:
        return self.edit(image.frame_index, self.inner.detect(image))


# ----------------------------------------------------------------------------- on simulated episodes
def test_false_boxes_never_become_nodes(episode: tuple[Workdir, str], tmp_path: Path) -> None:
    """One false box per frame on average, at random places with random labels: not one becomes a node
    with temporal fusion (every node matches a true object); without it they do."""
    work, ep = episode
    noise = DetectorNoiseConfig(false_positive_rate=1.0, false_positive_scores=(0.3, 0.9), seed=2)
    extra = {}
    for temporal in ("causal", "none"):
        copy = Workdir(tmp_path / temporal)
        shutil.copytree(work.root, copy.root)
        run_stage("graph", ep, _cfg(noise=noise, temporal=temporal), copy, force=True)
        extra[temporal] = evaluate_objects(copy, ep).unmatched_nodes
    assert extra["none"] > 50 and extra["causal"] == 0, extra


def test_a_lone_false_box_of_a_present_label_is_not_a_node(episode: tuple[Workdir, str]) -> None:
    """A single high-scoring false box (the label of an object in view, elsewhere on the table) at one
    frame: that frame's nodes are the ones without it."""
    work, ep = episode
    cfg = _cfg()
    clean, clean_stats = _build(work, ep, cfg)
    k = 40
    label = clean["node_labels"][k][_objects(clean, k)[0]]

    def add(f: int, dets: list[Detection]) -> list[Detection]:
        return [*dets, Detection(label, 0.99, (2.0, 60.0, 14.0, 72.0))] if f == k else dets

    cols, stats = _build(work, ep, cfg, lambda d: _Edit(d, add))
    assert stats["detections"] == clean_stats["detections"] + 1
    assert cols["node_positions"] == clean["node_positions"] and cols["detections"] == clean["detections"]


def test_a_missed_frame_keeps_the_node_flagged_predicted(episode: tuple[Workdir, str]) -> None:
    work, ep = episode
    cfg = _cfg()
    clean, _ = _build(work, ep, cfg)
    k = 60
    label = clean["node_labels"][k][_objects(clean, k)[0]]

    def drop(f: int, dets: list[Detection]) -> list[Detection]:
        return [d for d in dets if not (f in (k, k + 1) and d.label == label)]

    cols, stats = _build(work, ep, cfg, lambda d: _Edit(d, drop))
    for f in (k, k + 1):
        (node,) = _objects(cols, f, label)
        rec = next(r for r in cols["detections"][f] if r["node"] == node)
        assert rec["method"] == "predicted" and cols["node_valid"][f][node] and rec["valid"]
        assert np.isfinite(cols["node_positions"][f][node]).all()
        # A resting object: carried forward where it was.
        np.testing.assert_allclose(cols["node_positions"][f][node], cols["node_positions"][k - 1][node], atol=1e-12)
    assert stats["predicted_nodes"] >= 2
    assert _objects(cols, k + 2, label) and cols["node_positions"][k + 2] == clean["node_positions"][k + 2]


def test_a_resting_object_stays_steady_under_box_jitter(staged_work: Callable[..., Path], tmp_path: Path) -> None:
    """σ = 3 px box-edge jitter (masks clipped to the jittered box), 320x240: over every stretch of at
    least 40 frames where an object rests out of the grippers' reach, its node moves less than 2 mm once
    the first 15 frames have established the rest; each frame on its own moves several times more."""
    dest = tmp_path / "w"
    shutil.copytree(staged_work("align", resolution="320x240"), dest)
    work = Workdir(dest)
    (ep,) = work.episodes()
    labels, frame_index, truth, speed = true_object_centres(work, ep)
    inp = load_graph_inputs(ep, _cfg(), work)
    tcp = inp.robot_positions[:, list(inp.layout.end_effector_nodes)]
    spread: dict[str, float] = {}
    stretches = 0
    for temporal in ("causal", "none"):
        cols, _ = _build(work, ep, _cfg(noise=JITTER, temporal=temporal), inp=inp)
        worst = 0.0
        for o, label in enumerate(labels):
            reach = np.linalg.norm(tcp - truth[:, o][:, None], axis=2).min(axis=1)
            still = (speed[:, o] < 1e-3) & (reach > 0.15)
            run: list[int] = []
            for f in [*range(len(frame_index)), -1]:
                nodes = _objects(cols, f, label) if f >= 0 else []
                if f >= 0 and still[f] and len(nodes) == 1 and cols["node_valid"][f][nodes[0]]:
                    run.append(f)
                    continue
                if len(run) >= 40:
                    pts = np.array([cols["node_positions"][g][_objects(cols, g, label)[0]] for g in run[15:]])
                    worst = max(worst, float(np.linalg.norm(pts - pts[0], axis=1).max()))
                    stretches += temporal == "causal"
                run = []
        spread[temporal] = worst
    assert stretches >= 3, stretches
    assert 0.0 < spread["causal"] < 0.002 and spread["none"] > 4 * spread["causal"], spread


def _truncate(inp: GraphInputs, n: int) -> GraphInputs:
    return dataclasses.replace(
        inp, frames=inp.frames.slice(0, n), frame_index=inp.frame_index[:n], stamp_ns=inp.stamp_ns[:n], q=inp.q[:n],
        state_valid=inp.state_valid[:n], robot_positions=inp.robot_positions[:n],
        camera_T={c: T[:n] for c, T in inp.camera_T.items()}, link_T={k: T[:n] for k, T in inp.link_T.items()})


def test_nodes_are_causal_truncating_the_episode_leaves_earlier_frames_identical(
        episode: tuple[Workdir, str]) -> None:
    work, ep = episode
    cfg = _cfg(noise=DetectorNoiseConfig(box_jitter_px=3.0, miss_rate=0.1, false_positive_rate=0.2, seed=1))
    inp = load_graph_inputs(ep, cfg, work)
    full, _ = _build(work, ep, cfg, inp=inp)
    for k in (30, 97):
        part, _ = _build(work, ep, cfg, inp=_truncate(inp, k + 1))
        for name, column in full.items():
            assert json.dumps(part[name], sort_keys=True) == json.dumps(column[: k + 1], sort_keys=True), name


def test_noisy_detections_default_mode_accuracy(episode: tuple[Workdir, str], tmp_path: Path) -> None:
    """The issue's detector-like noise: temporal fusion keeps the default mode close to its noiseless
    accuracy and better than each frame on its own (at the tests' 160x120; the benchmark has 320x240
    and 640x480)."""
    work, ep = episode
    noise = DetectorNoiseConfig(box_jitter_px=3.0, miss_rate=0.1, false_positive_rate=0.2,
                                false_positive_scores=(0.3, 0.6), seed=1)
    got = {}
    for temporal in ("causal", "none"):
        copy = Workdir(tmp_path / temporal)
        shutil.copytree(work.root, copy.root)
        run_stage("graph", ep, _cfg(noise=noise, temporal=temporal), copy, force=True)
        ev = evaluate_objects(copy, ep)
        got[temporal] = (ev.summary(False), ev.missed, ev.unmatched_nodes)
    rest, missed, extra = got["causal"]
    assert extra == 0 and missed < got["none"][1]
    assert rest["median_mm"] <= 8.0 and rest["p95_mm"] <= 20.0, rest
    assert rest["p95_mm"] < got["none"][0]["p95_mm"], got


# ----------------------------------------------------------------------------- the tracker alone
def test_tracker_confirms_follows_and_releases() -> None:
    rng = np.random.default_rng(0)
    tr = Tracker(["cup"])
    rest = np.array([0.5, 0.1, 0.8])
    out = []
    for f in range(30):  # at rest, 2 mm noise; one far-off false measurement at frame 12
        ms = [Measurement("cup", rest + rng.normal(0, 0.002, 3))]
        if f == 12:
            ms.append(Measurement("cup", rest + np.array([0.3, 0.0, 0.0])))
        out.append(tr.step(f / 30, ms))
    assert out[0] == [] and all(len(n) == 1 for n in out[1:])  # confirmed at the second detection
    assert all(n[0].method == "fused" for n in out[6:])
    assert np.linalg.norm(out[-1][0].position - rest) < 0.002
    # Picked up: held measurements at the end effector, then carried while missed, then a release.
    ee = np.array([[0.5, 0.1, 0.82], [0.0, 0.0, 0.0]])
    n = tr.step(30 / 30, [Measurement("cup", ee[0], held_by=0)], ee)
    assert n[0].method == "grasp" and n[0].track == out[-1][0].track
    ee2 = ee + np.array([0.05, 0.0, 0.0])
    n = tr.step(31 / 30, [], ee2)
    assert n[0].method == "predicted" and np.allclose(n[0].position, ee2[0])
    for f in range(32, 32 + 10):  # missed for longer than MAX_PREDICTED frames: dropped
        n = tr.step(f / 30, [], ee2)
    assert n == []


def test_tracker_invalid_detections_need_two_frames_or_stand_in_for_a_track() -> None:
    tr = Tracker(["cup", "egg"])
    assert tr.step(0.0, [Measurement("egg", None, payload="e0")]) == []
    (n,) = tr.step(0.1, [Measurement("egg", None, payload="e1")])
    assert n.track == -1 and np.isnan(n.position).all() and n.payload == "e1"
    p = np.array([0.4, 0.0, 0.7])
    tr.step(0.2, [Measurement("cup", p)])
    tr.step(0.3, [Measurement("cup", p)])
    (n,) = tr.step(0.4, [Measurement("cup", None, payload="no depth")])
    assert n.method == "predicted" and n.payload == "no depth" and np.allclose(n.position, p)


# ----------------------------------------------------------------------------- boxes and noise
def test_box_filter_thresholds_nms_and_clipping() -> None:
    dets = [Detection("cup", 0.9, (10, 10, 50, 50)), Detection("cup", 0.8, (12, 11, 52, 49)),  # a duplicate
            Detection("cup", 0.7, (100, 100, 120, 130)), Detection("egg", 0.85, (11, 10, 50, 51)),  # other label
            Detection("egg", 0.3, (200, 10, 220, 30)), Detection("cup", 0.95, (-20, 230, 30, 260)),  # clipped
            Detection("cup", 0.9, (330, 10, 360, 40)), Detection("plate", 0.9, (0, 0, 5, 5))]
    kept, dropped = filter_detections(dets, 320, 240, ["cup", "egg"], 0.2, {"egg": 0.5}, 0.5)
    assert [(d.label, d.score) for d in kept] == [("cup", 0.9), ("cup", 0.7), ("egg", 0.85), ("cup", 0.95)]
    assert kept[3].bbox == (0.0, 230.0, 30.0, 240.0)
    assert dropped == {"class": 1, "outside": 1, "score": 1, "duplicate": 1}
    kept, _ = filter_detections(dets, 320, 240, ["cup", "egg"], 0.2, {}, 1.0)
    assert len(kept) == 6  # nms_iou = 1 keeps duplicates


def test_sim_false_boxes_use_the_configured_score_range() -> None:
    seg = np.zeros((120, 160), dtype=np.int32)
    seg[10:40, 10:40] = 1
    det = SimDetector({1: "cup"}, ["cup"], DetectorNoiseConfig(false_positive_rate=2.0,
                                                               false_positive_scores=(0.3, 0.6), seed=4), "ep")
    boxes = [d for f in range(100) for d in det.detect(DetectorInput("ep", "head", f, f, 160, 120, None,
                                                                     lambda: seg))
             if d.pixel_index() is None]
    scores = np.array([d.score for d in boxes])
    assert len(boxes) > 150 and scores.min() >= 0.3 and scores.max() <= 0.6 and scores.max() > 0.55


@pytest.mark.parametrize(("graph", "message"), [
    ({"nms_iou": float("nan")}, "nms_iou"),
    ({"nms_iou": 0.0}, "nms_iou"),
    ({"min_scores": {"fish": 1.5}}, r"\[graph.min_scores\] fish"),
    ({"min_scores": {"fsh": 0.5}}, "not one of"),
    ({"temporal": "online"}, "temporal"),
    ({"noise": {"false_positive_scores": [0.7, 0.3]}}, "false_positive_scores"),
    ({"noise": {"miss_rate": float("nan")}}, "miss_rate"),
    ({"noise": {"box_jitter_px": -1.0}}, "box_jitter_px"),
])
def test_graph_v2_keys_are_checked(graph: dict[str, Any], message: str, tmp_path: Path) -> None:
    import tomllib

    data = tomllib.loads(pipeline_for("food_preparation").read_text())
    noise = graph.pop("noise", None)
    data["graph"].update(graph)
    if noise:
        data["graph"]["noise"] = noise
    with pytest.raises(ConfigError, match=message):
        pipeline_from_dict(data, pipeline_for("food_preparation"))
    assert _cfg().graph.temporal == "causal" and _cfg().graph.nms_iou == 0.5


# ----------------------------------------------------------------------------- the compiled kernels
def test_pixel_list_path_and_kernels_equal_the_per_detection_reference(episode: tuple[Workdir, str]) -> None:
    """On the sim episode's frames, perfect and noisy, masks and box-only: the sim detector's pixel lists
    are the old ``seg == id`` masks, and the graph's path (``kernels.estimate_pixels``: pixel lists, the
    compiled centroid kernel) gives the reference's (``backprojection.estimate_point`` on full masks)
    validity, reasons, pixel counts and occlusion exactly, and its points to 1e-9 m."""
    from annotator.perception.backprojection import (
        estimate_point,
        foreground_mask,
        foreground_pixels,
        mask_nonzero,
    )
    from annotator.perception.detectors import box_of_mask, segmentation_labels
    from annotator.perception.inputs import frame_images
    from annotator.perception.kernels import estimate_pixels

    work, ep = episode
    cfg = _cfg()
    inp = load_graph_inputs(ep, cfg, work)
    K = inp.K["head"]
    images = frame_images(inp, cfg, "head")
    labels = segmentation_labels(inp.metadata)
    compared = amodal = 0
    for noise in (None, DetectorNoiseConfig(box_jitter_px=3.0, miss_rate=0.1, false_positive_rate=0.5, seed=1),
                  DetectorNoiseConfig(box_jitter_px=2.0, masks=False, seed=1)):
        det = SimDetector(labels, cfg.graph.classes, noise, ep)
        for f in range(0, len(inp.frame_index), 4):
            im = images(f)
            seg = im.segmentation() if im.segmentation else None
            for d in det.detect(DetectorInput(ep, "head", f, im.stamp_ns, im.width, im.height, None, im.segmentation)):
                mask = d.mask_image(im.width, im.height)
                if noise is None:
                    ids = [i for i, lab in labels.items() if lab == d.label]
                    assert mask is not None and seg is not None and np.array_equal(mask, np.isin(seg, ids))
                    assert d.bbox == box_of_mask(mask)
                if mask is None:
                    got = foreground_pixels(im.depth, K, d.bbox, 0.1, 4.0)
                    want = mask_nonzero(foreground_mask(im.depth, K, d.bbox, 0.1, 4.0))
                    assert all(np.array_equal(a, b) for a, b in zip(got, want, strict=True))
                for mode in ("center", "median", "centroid"):
                    a = estimate_point(im.depth, K, d.bbox, mask, mode, 0.1, 4.0)
                    b = estimate_pixels(im.depth, K, d.bbox, d.pixel_index(), mode, 0.1, 4.0)
                    assert (a.valid, a.reason, a.n_points, a.occluded) == (b.valid, b.reason, b.n_points, b.occluded)
                    np.testing.assert_allclose(b.point_cam, a.point_cam, atol=1e-9, rtol=0)
                    compared += 1
                    amodal += mode == "centroid" and a.occluded > 0.05
    assert compared > 1000 and amodal > 50, (compared, amodal)
