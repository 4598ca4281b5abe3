"""Detectors, image decoding and depth back-projection on synthetic images with a known truth.

The synthetic scenes are ray-cast here (ellipsoids on a table plane, pinhole camera) and stored the way
a log stores them (uint16 millimetres, raw or PNG), so the depth modes are checked against exact centres.
"""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from annotator.errors import DetectorError, GeometryError, MissingExtraError
from annotator.geometry import rpy_to_matrix
from annotator.perception.backprojection import (
    backproject,
    box_center,
    estimate_point,
    foreground_mask,
    intrinsics_matrix,
    project,
)
from annotator.perception.detectors import (
    DetectorInput,
    PrecomputedDetector,
    SimDetector,
    YoloWorldDetector,
    box_of_mask,
)
from annotator.perception.images import decode_depth, decode_ids


def camera(width: int, height: int, fovy_deg: float = 60.0) -> np.ndarray:
    f = 0.5 * height / np.tan(np.radians(fovy_deg) / 2)
    return np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])


def raycast(K: np.ndarray, w: int, h: int, ellipsoids: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
            plane: tuple[np.ndarray, float] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Depth (z, metres) and instance ids (1..n; 0 = plane or nothing) of ellipsoids (centre, R, semi-axes)."""
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    rays = backproject(u.ravel(), v.ravel(), np.ones(u.size), K)  # z = 1: the hit's t is its depth
    best = np.full(u.size, np.inf)
    ids = np.zeros(u.size, dtype=np.int32)
    if plane is not None:
        n, off = plane  # n . p = off
        with np.errstate(divide="ignore"):
            t = off / (rays @ n)
        best = np.where(t > 0, t, np.inf)
    for i, (c, R, a) in enumerate(ellipsoids, start=1):
        M = R @ np.diag(1.0 / np.asarray(a) ** 2) @ R.T
        A = np.einsum("ni,ij,nj->n", rays, M, rays)
        B = -2.0 * rays @ M @ c
        C = c @ M @ c - 1.0
        disc = B * B - 4 * A * C
        t = np.where(disc >= 0, (-B - np.sqrt(np.maximum(disc, 0))) / (2 * A), np.inf)
        hit = t < best
        best = np.where(hit, t, best)
        ids = np.where(hit, i, ids)
    depth = np.where(np.isfinite(best), best, 0.0)
    return depth.reshape(h, w), ids.reshape(h, w)


def as_logged_16uc1(depth_m: np.ndarray, pad: int = 0) -> dict[str, object]:
    """The ingest row of a 16UC1 millimetre image with ``pad`` bytes of row padding."""
    mm = np.clip(np.rint(depth_m * 1000), 0, 65535).astype("<u2")
    h, w = mm.shape
    rows = np.zeros((h, w * 2 + pad), dtype=np.uint8)
    rows[:, : w * 2] = mm.view(np.uint8).reshape(h, w * 2)
    return {"encoding": "16UC1", "width": w, "height": h, "step": w * 2 + pad, "data": rows.tobytes()}


def random_scene(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    c = np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.12, 0.12), rng.uniform(0.6, 1.1)])
    return c, rpy_to_matrix(rng.uniform(-3, 3, 3)), rng.uniform(0.015, 0.06, 3)


# --------------------------------------------------------------------------------- geometry basics


def test_backproject_and_project_are_inverse_in_ros_pixel_convention() -> None:
    K = camera(160, 120)
    u, v, d = np.array([0.0, 79.5, 159.0]), np.array([0.0, 59.5, 119.0]), np.array([0.5, 1.0, 2.0])
    P = backproject(u, v, d, K)
    np.testing.assert_allclose(P[1], [0.0, 0.0, 1.0])  # the principal point looks straight ahead
    np.testing.assert_allclose(project(P, K), np.stack([u, v], 1), atol=1e-12)
    # Pixel-edge boxes: the box around pixel (3, 4) alone is centred on that pixel.
    assert box_center([3, 4, 4, 5]) == (3.0, 4.0)
    assert intrinsics_matrix({"K": list(K.ravel())})[0, 0] == pytest.approx(K[0, 0])
    with pytest.raises(GeometryError, match="camera 'head'"):
        intrinsics_matrix({"K": [0.0] * 9}, "camera 'head'")


@pytest.mark.parametrize("size", [(160, 120), (320, 240)])
def test_centroid_mode_finds_ellipsoid_centres_and_beats_the_centre_pixel(size: tuple[int, int]) -> None:
    w, h = size
    K = camera(w, h)
    rng = np.random.default_rng(5)
    err: dict[str, list[float]] = {"center": [], "median": [], "centroid": []}
    for _ in range(25):
        c, R, a = random_scene(rng)
        depth_m, ids = raycast(K, w, h, [(c, R, a)])
        depth = decode_depth(as_logged_16uc1(depth_m, pad=4), 0.001)  # as logged: uint16 mm
        mask = ids == 1
        if mask.sum() < 6:
            continue
        for mode in err:
            est = estimate_point(depth, K, box_of_mask(mask), mask, mode, 0.1, 5.0)
            assert est.valid, est.reason
            err[mode].append(float(np.linalg.norm(np.asarray(est.point_cam) - c)))
    med = {m: float(np.median(e)) for m, e in err.items()}
    assert len(err["centroid"]) >= 20
    assert med["centroid"] < 0.006 and float(np.percentile(err["centroid"], 95)) < 0.015
    assert med["center"] > 2 * med["centroid"] and med["median"] > 2 * med["centroid"]
    # The centre pixel sees the near surface: its point is in front of the true centre.
    c, R, a = np.array([0.0, 0.0, 0.8]), np.eye(3), np.array([0.04, 0.04, 0.04])
    depth_m, ids = raycast(K, w, h, [(c, R, a)])
    est = estimate_point(depth_m.astype(np.float32), K, box_of_mask(ids == 1), ids == 1, "center", 0.1, 5)
    assert est.point_cam[2] == pytest.approx(0.76, abs=0.002)


def test_centroid_flat_disc_gets_no_spurious_push_back() -> None:
    """A thin, tilted disc (a plate) seen obliquely: the correction stays below its half thickness."""
    w, h = 320, 240
    K = camera(w, h)
    R = rpy_to_matrix([0.9, 0.0, 0.0])
    c = np.array([0.0, 0.05, 0.9])
    depth_m, ids = raycast(K, w, h, [(c, R, np.array([0.12, 0.12, 0.004]))])
    est = estimate_point(depth_m.astype(np.float32), K, box_of_mask(ids == 1), ids == 1, "centroid", 0.1, 5)
    assert np.linalg.norm(np.asarray(est.point_cam) - c) < 0.006


@pytest.mark.parametrize("size", [(160, 120), (320, 240)])
def test_centroid_completes_objects_partly_hidden_by_a_nearer_occluder(size: tuple[int, int]) -> None:
    """An ellipsoid partly behind a nearer bar (a finger, a hand) in front of a far background: the visible
    points' mean is pulled towards the visible part; the completed centre is not."""
    w, h = size
    K = camera(w, h)
    rng = np.random.default_rng(7)
    err, mean_err, occluded = [], [], []
    for _ in range(30):
        c, R, _ = random_scene(rng)
        a = rng.uniform(0.02, 0.06, 3)
        ang = rng.uniform(0, 2 * np.pi)
        bar = (c * 0.88 + np.array([np.cos(ang), np.sin(ang), 0.0]) * a.max() * rng.uniform(0.3, 0.8),
               rpy_to_matrix([0.0, 0.0, ang]), np.array([0.015, 0.08, 0.01]))
        depth_m, ids = raycast(K, w, h, [(c, R, a), bar], (np.array([0.0, 0.0, 1.0]), 1.5))
        depth = decode_depth(as_logged_16uc1(depth_m), 0.001)
        mask = ids == 1
        if mask.sum() < 6:
            continue
        est = estimate_point(depth, K, box_of_mask(mask), mask, "centroid", 0.1, 5.0)
        assert est.valid, est.reason
        rows, cols = np.nonzero(mask)
        err.append(float(np.linalg.norm(np.asarray(est.point_cam) - c)))
        mean_err.append(float(np.linalg.norm(backproject(cols, rows, depth[rows, cols], K).mean(axis=0) - c)))
        occluded.append(est.occluded)
    assert len(err) >= 25 and float(np.median(occluded)) > 0.2  # the bar does hide a good part of them
    assert float(np.median(err)) < 0.006 and float(np.percentile(err, 95)) < 0.012, (np.median(err), err)
    assert float(np.median(mean_err)) > 4 * float(np.median(err))


def test_box_only_detections_use_the_depth_foreground() -> None:
    w, h = 320, 240
    K = camera(w, h)
    pitch = np.radians(50.0)  # the camera looks down at the table
    up = np.array([0.0, -np.cos(pitch), -np.sin(pitch)])  # the table's normal in the optical frame
    c = np.array([0.02, 0.03, 0.85])
    r = 0.035
    depth_m, ids = raycast(K, w, h, [(c, np.eye(3), np.array([r, r, r]))], plane=(up, float(up @ c) - r))
    assert (ids == 1).sum() > 150 and (depth_m[ids == 0] > 0).mean() > 0.5  # the table fills the view
    box = box_of_mask(ids == 1)
    fg = foreground_mask(depth_m.astype(np.float32), K, box, 0.1, 5.0)
    assert (fg & (ids == 1)).sum() > 0.8 * (ids == 1).sum()
    est = estimate_point(depth_m.astype(np.float32), K, box, None, "centroid", 0.1, 5.0)
    assert est.valid and np.linalg.norm(np.asarray(est.point_cam) - c) < 0.015


def test_invalid_depth_is_flagged_never_placed_at_the_origin() -> None:
    K = camera(160, 120)
    depth = np.zeros((120, 160), dtype=np.float32)
    mask = np.zeros((120, 160), dtype=bool)
    mask[50:60, 70:80] = True
    for mode in ("center", "median", "centroid"):
        est = estimate_point(depth, K, [70, 50, 80, 60], mask, mode, 0.1, 4.0)
        assert not est.valid and np.isnan(est.point_cam).all() and "no depth" in est.reason
    depth[mask] = 4.5
    est = estimate_point(depth, K, [70, 50, 80, 60], mask, "median", 0.1, 4.0)
    assert not est.valid and "out of range" in est.reason and "4.500" in est.reason
    depth[mask] = np.nan
    assert not estimate_point(depth, K, [70, 50, 80, 60], mask, "centroid", 0.1, 4.0).valid
    assert estimate_point(None, K, [70, 50, 80, 60], mask, "centroid", 0.1, 4.0).reason == "no depth image at this frame"
    # A hole at the centre pixel only: the paper's mode fails, the mask-based modes do not.
    depth[mask] = 1.0
    depth[55, 75] = 0.0
    assert not estimate_point(depth, K, [70, 50, 80, 60], mask, "center", 0.1, 4.0).valid
    assert estimate_point(depth, K, [70, 50, 80, 60], mask, "median", 0.1, 4.0).depth_m == pytest.approx(1.0)


# --------------------------------------------------------------------------------- image decoding


def test_depth_decoding_formats_and_refusals() -> None:
    import cv2

    rng = np.random.default_rng(0)
    mm = rng.integers(0, 5000, (12, 16)).astype(np.uint16)
    row = as_logged_16uc1(mm / 1000.0, pad=6)
    np.testing.assert_allclose(decode_depth(row, 0.001), mm * np.float32(0.001), rtol=1e-6)
    ok, png = cv2.imencode(".png", mm)
    np.testing.assert_array_equal(decode_depth({"encoding": "png", "width": 16, "height": 12, "step": 0,
                                                "data": png.tobytes()}, 0.001), mm * np.float32(0.001))
    f32 = (mm / 1000.0).astype("<f4")
    np.testing.assert_array_equal(decode_depth({"encoding": "32FC1", "width": 16, "height": 12, "step": 64,
                                                "data": f32.tobytes()}, 0.001), f32)
    ok, png8 = cv2.imencode(".png", (mm // 20).astype(np.uint8))
    with pytest.raises(GeometryError, match="8 bits"):
        decode_depth({"encoding": "png", "width": 16, "height": 12, "step": 0, "data": png8.tobytes()}, 0.001)
    with pytest.raises(GeometryError, match="too short"):
        decode_depth({"encoding": "16UC1", "width": 16, "height": 12, "step": 32, "data": b"\0" * 100}, 0.001)
    ids = decode_ids({"encoding": "mono16", "width": 16, "height": 12, "step": 32, "data": mm.astype("<u2").tobytes()})
    np.testing.assert_array_equal(ids, mm)


# --------------------------------------------------------------------------------- detectors


def _seg_input(seg: np.ndarray, frame: int = 0) -> DetectorInput:
    return DetectorInput("ep", "head", frame, 1000 + frame, seg.shape[1], seg.shape[0], None, lambda: seg)


def _noise(**kw: object) -> SimpleNamespace:
    base = {"box_jitter_px": 0.0, "miss_rate": 0.0, "false_positive_rate": 0.0, "seed": 0, "masks": True}
    base.update(kw)
    return SimpleNamespace(**base)


def test_sim_detector_boxes_masks_and_class_filter() -> None:
    seg = np.zeros((40, 60), dtype=np.int32)
    seg[5:10, 20:31] = 2  # tomato
    seg[20:30, 2:6] = 1  # egg
    seg[30:35, 40:50] = 100  # a gripper: not a class
    det = SimDetector({1: "egg", 2: "tomato", 100: "left_gripper", 7: "fish"}, ["tomato", "egg", "fish"])
    out = det.detect(_seg_input(seg))
    assert [d.label for d in out] == ["tomato", "egg"]  # classes order; absent fish not reported
    assert out[0].bbox == (20.0, 5.0, 31.0, 10.0) and out[0].score == 1.0
    assert out[0].mask is None and out[0].pixels is not None and len(out[0].pixels) == 55
    m = out[0].mask_image(60, 40)
    assert m is not None and np.array_equal(m, seg == 2)
    with pytest.raises(DetectorError, match="classes"):
        SimDetector({1: "egg"}, [])


def test_sim_detector_noise_is_seeded_and_emulates_a_real_detector() -> None:
    seg = np.zeros((120, 160), dtype=np.int32)
    for i in range(1, 6):
        seg[10 + 20 * (i - 1): 25 + 20 * (i - 1), 30:60] = i
    labels = {i: f"o{i}" for i in range(1, 6)}
    classes = [f"o{i}" for i in range(1, 6)]
    noisy = SimDetector(labels, classes, _noise(box_jitter_px=2.0, seed=3), "ep")
    a = [noisy.detect(_seg_input(seg, f)) for f in range(20)]
    b = [SimDetector(labels, classes, _noise(box_jitter_px=2.0, seed=3), "ep").detect(_seg_input(seg, f))
         for f in range(20)]
    c = [SimDetector(labels, classes, _noise(box_jitter_px=2.0, seed=4), "ep").detect(_seg_input(seg, f))
         for f in range(20)]
    assert [[d.bbox for d in x] for x in a] == [[d.bbox for d in x] for x in b]
    assert [[d.bbox for d in x] for x in a] != [[d.bbox for d in x] for x in c]
    shifts = np.array([np.subtract(d.bbox, (30, 10 + 20 * k, 60, 25 + 20 * k)) for x in a for k, d in enumerate(x)])
    assert 1.0 < shifts.std() < 3.0
    misses = SimDetector(labels, classes, _noise(miss_rate=0.5, seed=1), "ep")
    counts = [len(misses.detect(_seg_input(seg, f))) for f in range(200)]
    assert 0.4 < 1 - np.mean(counts) / 5 < 0.6
    fp = SimDetector(labels, classes, _noise(false_positive_rate=1.0, seed=1), "ep")
    extra = [d for f in range(200) for d in fp.detect(_seg_input(seg, f)) if d.pixel_index() is None]
    assert 150 < len(extra) < 250 and all(d.score < 0.7 for d in extra)
    boxes_only = SimDetector(labels, classes, _noise(masks=False), "ep").detect(_seg_input(seg))
    assert len(boxes_only) == 5 and all(d.pixel_index() is None for d in boxes_only)


def _write_jsonl(path: Path, lines: list[object]) -> Path:
    path.write_text("".join((x if isinstance(x, str) else json.dumps(x)) + "\n" for x in lines))
    return path


def test_precomputed_detector_reads_json_lines(tmp_path: Path) -> None:
    p = _write_jsonl(tmp_path / "det.jsonl", [
        {"episode": "ep", "camera": "head", "stamp_ns": 1005,
         "detections": [{"label": "egg", "score": 0.9, "bbox": [1, 2, 10, 12]},
                        {"label": "chair", "score": 0.8, "bbox": [0, 0, 5, 5]},
                        {"label": "tomato", "score": 0.4, "bbox": [150, 100, 170, 130]}]},
        {"episode": "ep", "camera": "head", "stamp_ns": 1006, "detections": []},
        "",
    ])
    det = PrecomputedDetector(p, ["egg", "tomato"])
    out = det.detect(DetectorInput("ep", "head", 5, 1005, 160, 120))
    assert [(d.label, d.score) for d in out] == [("egg", 0.9), ("tomato", 0.4)]
    assert out[1].bbox == (150.0, 100.0, 160.0, 120.0)  # clipped to the image
    assert det.detect(DetectorInput("ep", "head", 6, 1006, 160, 120)) == []
    assert det.detect(DetectorInput("ep", "head", 7, 999, 160, 120)) == []
    assert det.covers("ep", "head") and not det.covers("other", "head")


@pytest.mark.parametrize(("line", "message"), [
    ("{not json", r"det\.jsonl:2: not valid JSON"),
    ('{"episode": "ep", "camera": "head", "detections": []}', r":2: key 'stamp_ns'"),
    ('{"episode": "ep", "camera": "head", "stamp_ns": 1, "detections": [{"label": "egg", "bbox": [5, 5, 1, 9]}]}',
     r":2: detections\[0\]: 'bbox'"),
    ('{"episode": "ep", "camera": "head", "stamp_ns": 1, "detections": [{"label": "egg", "bbox": [1, 2, 3]}]}',
     r"x1, y1, x2, y2"),
    ('{"episode": "ep", "camera": "head", "stamp_ns": 7, "detections": []}', r":2: a second line"),
])
def test_precomputed_detector_names_the_line_of_a_bad_record(tmp_path: Path, line: str, message: str) -> None:
    p = _write_jsonl(tmp_path / "det.jsonl", [{"episode": "ep", "camera": "head", "stamp_ns": 7, "detections": []},
                                              line])
    with pytest.raises(DetectorError, match=message):
        PrecomputedDetector(p)
    with pytest.raises(DetectorError, match="not found"):
        PrecomputedDetector(tmp_path / "missing.jsonl")


def test_yolo_world_fails_clearly_without_weights_or_extra(tmp_path: Path) -> None:
    with pytest.raises(DetectorError, match=r"weights file not found"):
        YoloWorldDetector(tmp_path / "yolov8s-worldv2.pt", ["egg"])
    with pytest.raises(DetectorError, match="classes is empty"):
        YoloWorldDetector(tmp_path / "yolov8s-worldv2.pt", [])
    weights = tmp_path / "fake.pt"
    weights.write_bytes(b"not a checkpoint")
    try:
        import ultralytics  # noqa: F401
    except ImportError:
        with pytest.raises(MissingExtraError, match=r"graphcot-annotator\[yolo\]"):
            YoloWorldDetector(weights, ["egg"])
    else:  # pragma: no cover - only where the extra is installed
        with pytest.raises(DetectorError, match="cannot load"):
            YoloWorldDetector(weights, ["egg"])
