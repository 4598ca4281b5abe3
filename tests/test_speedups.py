"""The fast paths of the pipeline-speed work give the same arrays, bit for bit, as the plain numpy /
pyarrow code they replace (the stage outputs must stay byte-identical)."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest

from annotator.perception import backprojection as bp
from annotator.perception.backprojection import mask_nonzero
from annotator.perception.detectors import DetectorInput, SimDetector
from annotator.perception.grasp import voxel_means as _voxel_means
from annotator.shards.columns import DEPTH_RAW, CameraPlan
from annotator.shards.payloads import _depth_is_mm_already, depth_to_mm
from annotator.sources.payloads import binary_array as _binary_array


def _voxel_means_reference(points: np.ndarray, size: float) -> np.ndarray:
    keys = np.floor(points / size).astype(np.int64)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    sums = np.zeros((len(counts), 3))
    np.add.at(sums, inverse.ravel(), points)
    return sums / counts[:, None]


@pytest.mark.parametrize("n", [1, 2, 50, 4000])
@pytest.mark.parametrize("spread", [0.0, 0.03, 0.5, 1e9])  # one cube, an object, a room, not packable
def test_voxel_means_equal_unique_rows(n: int, spread: float) -> None:
    rng = np.random.default_rng(n)
    pts = rng.normal(0.0, spread, (n, 3)) + np.array([0.6, -0.3, 0.8])
    got, want = _voxel_means(pts, 0.004), _voxel_means_reference(pts, 0.004)
    assert got.shape == want.shape
    assert got.tobytes() == want.tobytes()
    assert _voxel_means(np.zeros((0, 3)), 0.004).shape == (0, 3)


def test_mask_nonzero_equals_nonzero() -> None:
    rng = np.random.default_rng(1)
    for _ in range(20):
        m = np.zeros((48, 64), dtype=bool)
        r0, c0 = rng.integers(0, 40), rng.integers(0, 56)
        m[r0 : r0 + rng.integers(1, 8), c0 : c0 + rng.integers(1, 8)] = rng.random() < 0.9
        m[rng.integers(0, 48), rng.integers(0, 64)] = True
        for a, b in zip(mask_nonzero(m), np.nonzero(m), strict=True):
            assert a.dtype == b.dtype and np.array_equal(a, b)
    empty = np.zeros((4, 5), dtype=bool)
    assert all(len(a) == 0 for a in mask_nonzero(empty))


def test_sim_detector_reports_exactly_the_wanted_ids_present() -> None:
    seg = np.zeros((30, 40), dtype=np.int32)
    seg[3:9, 4:10], seg[20:25, 30:39], seg[0, 0] = 2, 101, 7
    labels = {1: "apple", 2: "banana", 7: "plate", 101: "right_gripper"}
    det = SimDetector(labels, ["plate", "banana", "apple"])
    out = det.detect(DetectorInput("ep", "head", 0, 0, 40, 30, None, lambda: seg))
    present = set(np.unique(seg).tolist())
    assert [d.label for d in out] == [labels[i] for i in (7, 2) if i in present]  # classes order; no apple
    assert out[0].bbox == (0.0, 0.0, 1.0, 1.0) and out[1].bbox == (4.0, 3.0, 10.0, 9.0)
    assert out[1].pixels is not None and np.array_equal(out[1].mask_image(40, 30), seg == 2)


def test_binary_array_equals_pa_array() -> None:
    rng = np.random.default_rng(2)
    arrays = [rng.integers(0, 256, k, dtype=np.uint8) for k in (0, 7, 300)]
    values = [arrays[0], b"jpeg-bytes", arrays[1], arrays[2][:100]]
    got = _binary_array(values, pa.binary())
    want = pa.array([v.tobytes() if isinstance(v, np.ndarray) else v for v in values], type=pa.binary())
    assert got.equals(want)


def test_depth_passthrough_only_when_bytes_are_already_mm() -> None:
    h, w = 4, 5
    mm = np.arange(h * w, dtype="<u2").reshape(h, w)
    plan = CameraPlan("head", "head.rgb", "head.depth", "jpeg", w, h, DEPTH_RAW, (h, w), 0.001)

    def table(step: int, data: bytes, enc: str = "16UC1") -> pa.Table:
        return pa.table({"encoding": [enc, None], "width": [w, None], "height": [h, None],
                         "step": [step, None], "data": pa.array([data, None], pa.binary())})

    t = table(2 * w, mm.tobytes())
    assert _depth_is_mm_already(t, plan)
    assert t.column("data")[0].as_py() == depth_to_mm(mm.tobytes(), "16UC1", w, h, 2 * w, 0.001).tobytes()
    padded = np.zeros((h, w + 1), dtype="<u2")
    padded[:, :w] = mm
    assert not _depth_is_mm_already(table(2 * (w + 1), padded.tobytes()), plan)  # row padding: re-packed
    assert not _depth_is_mm_already(table(4 * w, np.zeros((h, w), "<f4").tobytes(), "32FC1"), plan)
    scaled = CameraPlan("head", "head.rgb", "head.depth", "jpeg", w, h, DEPTH_RAW, (h, w), 0.0001)
    assert not _depth_is_mm_already(t, scaled)
    other_shape = CameraPlan("head", "head.rgb", "head.depth", "jpeg", w, h, DEPTH_RAW, (w, h), 0.001)
    assert not _depth_is_mm_already(t, other_shape)  # the loop raises its SchemaError


def test_median_equals_numpy_median() -> None:
    from annotator.perception.backprojection import _median

    rng = np.random.default_rng(5)
    for n in (1, 2, 3, 4, 17, 1000, 1001):
        for _ in range(5):
            x = rng.normal(1.0, 0.01, n)
            x[rng.random(n) < 0.3] = 0.995  # ties
            assert _median(x) == float(np.median(x))


# The per-pixel-list versions the window code replaced, kept as references.
def _occluded_fraction_reference(depth: np.ndarray, mask: np.ndarray, min_depth: float, max_depth: float,
                      nz: tuple[np.ndarray, np.ndarray] | None = None) -> float:
    """Fraction of the mask's edge pixels that have a 4-neighbour outside the mask which is nearer (by
    ``bp.OCCLUSION_STEP_M``) or has no valid depth: the object continues behind something there.
    ``nz``: ``mask_nonzero(mask)`` when the caller has it."""
    rows, cols = mask_nonzero(mask)
    if rows.size == 0:
        return 0.0
    r0, r1, c0, c1 = rows.min(), rows.max() + 1, cols.min(), cols.max() + 1
    H, W = mask.shape
    # The mask's bounding box plus a one-pixel ring (NaN beyond the image).
    pad_m = np.zeros((r1 - r0 + 2, c1 - c0 + 2), dtype=bool)
    pad_m[1:-1, 1:-1] = mask[r0:r1, c0:c1]
    pad_d = np.full(pad_m.shape, np.nan)
    rr0, rr1, cc0, cc1 = max(r0 - 1, 0), min(r1 + 1, H), max(c0 - 1, 0), min(c1 + 1, W)
    pad_d[rr0 - r0 + 1: rr1 - r0 + 1, cc0 - c0 + 1: cc1 - c0 + 1] = depth[rr0:rr1, cc0:cc1]
    mask = mask[r0:r1, c0:c1]
    depth = depth[r0:r1, c0:c1]
    h, w = mask.shape
    edge = np.zeros_like(mask)
    occ = np.zeros_like(mask)
    with np.errstate(invalid="ignore"):
        for dy, dx in ((-1, 0), (1, 0), (0, -1), (0, 1)):
            nm = pad_m[1 + dy: 1 + dy + h, 1 + dx: 1 + dx + w]
            nd = pad_d[1 + dy: 1 + dy + h, 1 + dx: 1 + dx + w]
            out = mask & ~nm
            edge |= out
            nearer = nd < depth - bp.OCCLUSION_STEP_M
            occ |= out & nearer & bp.valid_depth(nd, min_depth, max_depth)
    n = int(edge.sum())
    return float(occ.sum()) / n if n else 0.0


def _silhouette_points_reference(depth: np.ndarray, mask: np.ndarray, min_depth: float, max_depth: float,
                      nz: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Sub-pixel points (N, 2) in K's convention on the mask's outline where the object meets something
    not nearer (by ``bp.OCCLUSION_STEP_M``) with valid depth: the object's own silhouette, not an occluder's
    edge, the image border or a hole in the depth. ``nz``: ``mask_nonzero(mask)`` when known."""
    h, w = mask.shape
    rows, cols = mask_nonzero(mask)
    d0 = depth[rows, cols].astype(np.float64)
    out = []
    for dy, dx in ((-1, 0), (1, 0), (0, -1), (0, 1)):
        r2, c2 = rows + dy, cols + dx
        inside = (r2 >= 0) & (r2 < h) & (c2 >= 0) & (c2 < w)
        r2, c2 = np.clip(r2, 0, h - 1), np.clip(c2, 0, w - 1)
        nd = depth[r2, c2].astype(np.float64)
        with np.errstate(invalid="ignore"):
            edge = inside & ~mask[r2, c2] & bp.valid_depth(nd, min_depth, max_depth) & ~(nd < d0 - bp.OCCLUSION_STEP_M)
        out.append(np.stack([cols[edge] + 0.5 * dx, rows[edge] + 0.5 * dy], axis=1))
    return np.concatenate(out).astype(np.float64)


def test_window_occlusion_and_silhouette_equal_the_pixel_list_code() -> None:
    """Bit for bit, for masks inside the image, on its border, with holes, NaN and occluders."""
    rng = np.random.default_rng(3)
    hidden = 0
    for trial in range(200):
        h, w = 40, 56
        depth = rng.uniform(0.5, 1.5, (h, w)).astype(np.float32)
        depth[rng.random((h, w)) < 0.05] = 0.0
        if trial % 3 == 0:
            depth[rng.random((h, w)) < 0.05] = np.nan
        mask = np.zeros((h, w), dtype=bool)
        r0, c0 = int(rng.integers(-5, h - 3)), int(rng.integers(-5, w - 3))
        r1, c1 = r0 + int(rng.integers(2, 20)), c0 + int(rng.integers(2, 20))
        mask[max(r0, 0) : max(r1, 0), max(c0, 0) : max(c1, 0)] = True
        mask &= rng.random((h, w)) < 0.9
        depth[mask] = np.float32(1.0) + rng.normal(0, 0.004, int(mask.sum())).astype(np.float32)
        got = bp.occluded_fraction(depth, mask, 0.1, 4.0)
        assert got == _occluded_fraction_reference(depth, mask, 0.1, 4.0)
        sil = bp.silhouette_points(depth, mask, 0.1, 4.0)
        want = _silhouette_points_reference(depth, mask, 0.1, 4.0)
        assert sil.shape == want.shape and sil.tobytes() == want.tobytes()
        hidden += got > 0
    assert hidden > 50
