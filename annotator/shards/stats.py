"""Normalisation statistics of the shards: weighted per-joint moments and exact quantiles."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from annotator.errors import SchemaError

QUANTILES = {"q01": 0.01, "q99": 0.99}

@dataclass
class WeightedValues:
    """Per-joint values with integer weights (how many rows/chunk entries each value stands for)."""

    values: np.ndarray  # [n, J] float64
    weights: np.ndarray  # [n] int64


def weighted_stats(wv: WeightedValues) -> dict[str, Any]:
    """mean, std (population), min, max, q01, q99 (exact, inverted CDF) and count, per joint."""
    w = wv.weights.astype(np.float64)
    keep = wv.weights > 0
    v, w = wv.values[keep], w[keep]
    count = int(wv.weights.sum())
    if count == 0:
        raise SchemaError("statistics: no values (every row is padding)")
    mean = (v * w[:, None]).sum(axis=0) / w.sum()
    var = (((v - mean) ** 2) * w[:, None]).sum(axis=0) / w.sum()
    out: dict[str, Any] = {
        "count": count,
        "mean": mean.tolist(),
        "std": np.sqrt(var).tolist(),
        "min": v.min(axis=0).tolist(),
        "max": v.max(axis=0).tolist(),
    }
    for key, q in QUANTILES.items():
        out[key] = [
            float(np.quantile(v[:, j], q, method="inverted_cdf", weights=w)) for j in range(v.shape[1])
        ]
    return out


def merge_moments(parts: list[dict[str, Any]]) -> dict[str, Any]:
    """Merge per-episode count/mean/std/min/max (Chan et al.'s parallel variance)."""
    n = 0.0
    mean = np.zeros(len(parts[0]["mean"]))
    m2 = np.zeros_like(mean)
    for p in parts:
        nb, mb = float(p["count"]), np.asarray(p["mean"])
        m2b = np.asarray(p["std"]) ** 2 * nb
        delta = mb - mean
        tot = n + nb
        mean = mean + delta * nb / tot
        m2 = m2 + m2b + delta**2 * n * nb / tot
        n = tot
    return {
        "count": int(n),
        "mean": mean.tolist(),
        "std": np.sqrt(m2 / n).tolist(),
        "min": np.min([p["min"] for p in parts], axis=0).tolist(),
        "max": np.max([p["max"] for p in parts], axis=0).tolist(),
    }


def merged_stats(per_episode: list[dict[str, Any]], values: list[WeightedValues]) -> dict[str, Any]:
    """Moments merged from the episodes; quantiles exact over all rows (weighted inverted CDF)."""
    merged = merge_moments(per_episode)
    allv = WeightedValues(
        np.concatenate([v.values for v in values]), np.concatenate([v.weights for v in values])
    )
    exact = weighted_stats(allv)
    for key in QUANTILES:
        merged[key] = exact[key]
    return merged
