"""LeRobot's statistics: ``{min, max, mean, std, count, q01, q10, q50, q90, q99}`` per feature.

Vectors (state, action): over the rows, exact quantiles (NumPy's linear interpolation). Cameras: per
channel over every pixel of every frame in [0, 1], shape (3, 1, 1) as LeRobot's ``compute_stats``;
from 256-bin histograms of the uint8 pixels, so moments and quantiles are exact and merge by adding.
"""

from __future__ import annotations

from typing import Any

import numpy as np

QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}


def vector_stats(x: np.ndarray) -> dict[str, Any]:
    x = np.asarray(x, dtype=np.float64).reshape(len(x), -1)
    if not len(x):
        x = np.zeros((1, x.shape[1]))
    out: dict[str, Any] = {
        "min": x.min(axis=0).tolist(),
        "max": x.max(axis=0).tolist(),
        "mean": x.mean(axis=0).tolist(),
        "std": x.std(axis=0).tolist(),
        "count": [int(len(x))],
    }
    for name, q in QUANTILES.items():
        out[name] = np.quantile(x, q, axis=0).tolist()
    return out


class ImageHistogram:
    """Per-channel pixel histograms of one camera's frames."""

    def __init__(self) -> None:
        self.hist = np.zeros((3, 256), dtype=np.int64)
        self.frames = 0

    def add(self, rgb: np.ndarray) -> None:
        for c in range(3):
            self.hist[c] += np.bincount(rgb[:, :, c].reshape(-1), minlength=256)
        self.frames += 1

    def merge(self, other: ImageHistogram) -> None:
        self.hist += other.hist
        self.frames += other.frames

    def stats(self) -> dict[str, Any]:
        v = np.arange(256, dtype=np.float64) / 255.0
        n = self.hist.sum(axis=1).astype(np.float64)
        n_safe = np.maximum(n, 1.0)
        mean = (self.hist * v).sum(axis=1) / n_safe
        var = (self.hist * (v[None, :] - mean[:, None]) ** 2).sum(axis=1) / n_safe
        nz = [np.flatnonzero(h) for h in self.hist]
        lo = np.array([v[i[0]] if len(i) else 0.0 for i in nz])
        hi = np.array([v[i[-1]] if len(i) else 0.0 for i in nz])

        def col(a: np.ndarray) -> list[list[list[float]]]:
            return [[[float(x)]] for x in a]

        out: dict[str, Any] = {
            "min": col(lo),
            "max": col(hi),
            "mean": col(mean),
            "std": col(np.sqrt(var)),
            "count": [int(self.frames)],
        }
        cdf = np.cumsum(self.hist, axis=1)
        for name, q in QUANTILES.items():
            idx = [
                int(np.searchsorted(cdf[c], q * cdf[c, -1], side="left")) if cdf[c, -1] else 0
                for c in range(3)
            ]
            out[name] = col(np.array([v[min(i, 255)] for i in idx]))
        return out


def flat_columns(feature: str, stats: dict[str, Any]) -> dict[str, Any]:
    """``stats/<feature>/<stat>`` columns of a v3.0 episodes row."""
    return {f"stats/{feature}/{k}": v for k, v in stats.items()}
