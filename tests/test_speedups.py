"""The fast paths of the pipeline-speed work give the same arrays, bit for bit, as the plain numpy /
pyarrow code they replace (the stage outputs must stay byte-identical)."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest

from annotator.perception.backprojection import mask_nonzero
from annotator.perception.detectors import DetectorInput, SimDetector
from annotator.stages.graph import _voxel_means
from annotator.stages.ingest import _binary_array
from annotator.stages.shard import DEPTH_RAW, CameraPlan, _depth_is_mm_already, depth_to_mm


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
    assert out[1].mask is not None and np.array_equal(out[1].mask, seg == 2)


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
