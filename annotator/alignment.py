"""Pure alignment rules over numpy stamp and value arrays (no I/O, no configuration).

Every stamp is int64 nanoseconds on one clock. The rules, as the align stage applies them:

- **Nearest within tolerance** (``match_nearest``): each reference stamp takes the nearest stamp of
  another stream if ``|dt| <= tolerance``; otherwise it is unmatched, never paired with a far one.
  Ties go to the earlier partner. A partner is used at most once: where several reference stamps have
  the same nearest partner, the pairing becomes the order-preserving one-to-one assignment within
  tolerance with the most pairs and then the least total |dt| (this matters when two cameras run
  about half a period apart); where no partner is shared that is exactly the nearest pairing.
- **Joint sampling** (``sample_at``): ``interpolate`` is linear between the two samples bracketing the
  stamp, ``previous`` the latest sample at or before it, ``nearest`` the nearest (ties: the earlier).
  In every mode a stamp is refused (valid = false, values NaN) when it lies outside the stream
  (before its first or after its last sample) or when the bracketing gap (the later minus the
  earlier bracketing sample, 0 on an exact hit) exceeds ``max_gap_ns``.
- **Hold** (``hold_previous``): the sample in effect at each stamp (the latest at or before it),
  refused when there is none or when it is older than ``max_age_ns``.
- **Blocks** (``blocks_between``): for stamp ``t_i`` the samples in ``(t_i, t_{i+1}]``; the last stamp
  gets an empty block. ``K`` is the largest count (at least 1); blocks are zero-padded with a mask.
- **Dropped frames** (``estimate_dropped``): every gap longer than 1.5 periods hides
  ``round(gap / period) - 1`` frames; the period is the median difference (so the estimate holds while
  most gaps are single periods, i.e. while fewer than about a third of the frames are missing).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

I64 = npt.NDArray[np.int64]
F64 = npt.NDArray[np.float64]
B = npt.NDArray[np.bool_]

SampleMode = Literal["interpolate", "previous", "nearest"]


# ----------------------------------------------------------------------------- stamp checks
def first_non_increasing(stamps: npt.ArrayLike) -> int | None:
    """The first row ``i`` with ``stamps[i] <= stamps[i-1]``, or None when strictly increasing."""
    s = np.asarray(stamps, dtype=np.int64)
    if s.size < 2:
        return None
    bad = np.flatnonzero(np.diff(s) <= 0)
    return int(bad[0]) + 1 if bad.size else None


def sort_order(stamps: npt.ArrayLike) -> tuple[I64, int]:
    """A stable order that sorts ``stamps``, and how many rows are out of order (stamp < a predecessor)."""
    s = np.asarray(stamps, dtype=np.int64)
    order = np.argsort(s, kind="stable").astype(np.int64)
    if s.size < 2:
        return order, 0
    out_of_order = int(np.count_nonzero(s < np.maximum.accumulate(s)))
    return order, out_of_order


def first_duplicate(sorted_stamps: npt.ArrayLike) -> int | None:
    """The first position ``i`` of a sorted array with ``s[i] == s[i-1]``, or None."""
    s = np.asarray(sorted_stamps, dtype=np.int64)
    if s.size < 2:
        return None
    dup = np.flatnonzero(np.diff(s) == 0)
    return int(dup[0]) + 1 if dup.size else None


def median_period_ns(sorted_stamps: npt.ArrayLike) -> int:
    """Median difference of consecutive stamps (0 with fewer than two stamps)."""
    s = np.asarray(sorted_stamps, dtype=np.int64)
    if s.size < 2:
        return 0
    return int(np.median(np.diff(s)))


def estimate_dropped(sorted_stamps: npt.ArrayLike, period_ns: int | None = None) -> int:
    """Frames missing inside the stream: each gap > 1.5 periods hides ``round(gap/period) - 1``."""
    s = np.asarray(sorted_stamps, dtype=np.int64)
    period = median_period_ns(s) if period_ns is None else int(period_ns)
    if s.size < 2 or period <= 0:
        return 0
    gaps = np.diff(s).astype(np.float64)
    big = gaps[gaps > 1.5 * period]
    return int(np.sum(np.rint(big / period).astype(np.int64) - 1))


# ----------------------------------------------------------------------------- nearest matching
@dataclass(frozen=True)
class Match:
    """Per reference stamp: the partner's position in the sorted other stream (-1 if none) and dt."""

    index: I64
    # partner − reference (ns); 0 where unmatched.
    dt_ns: I64
    # How many reference stamps shared their nearest partner with another (resolved one-to-one).
    conflicts: int
    # How many reference stamps were paired with a partner other than their nearest.
    reassigned: int = 0

    @property
    def valid(self) -> B:
        return self.index >= 0


def _nearest_index(sorted_other: I64, query: I64) -> I64:
    """Index of the nearest element of a sorted non-empty array (ties: the earlier one)."""
    m = sorted_other.size
    i = np.searchsorted(sorted_other, query, side="left")
    lo = np.clip(i - 1, 0, m - 1)
    hi = np.clip(i, 0, m - 1)
    d_lo = query - sorted_other[lo]
    d_hi = sorted_other[hi] - query
    take_hi = (i < m) & ((i == 0) | (d_hi < d_lo))
    return np.where(take_hi, hi, lo).astype(np.int64)


def match_nearest(reference: npt.ArrayLike, other: npt.ArrayLike, tolerance_ns: int, unique: bool = True) -> Match:
    """Pair each reference stamp with a stamp of ``other`` (sorted, unique) within ``tolerance_ns``.

    Each reference stamp takes its nearest partner (ties: the earlier). With ``unique`` (the default),
    when that would use a partner twice, the pairing is instead the one-to-one, order-preserving
    assignment that pairs the most reference stamps within tolerance and, among those, has the least
    total |dt| (``assign_one_to_one``); where no partner is shared that is exactly the nearest pairing.
    """
    ref = np.asarray(reference, dtype=np.int64)
    oth = np.asarray(other, dtype=np.int64)
    n = ref.size
    if n == 0 or oth.size == 0:
        return Match(np.full(n, -1, np.int64), np.zeros(n, np.int64), 0)
    tol = int(tolerance_ns)
    idx = _nearest_index(oth, ref)
    dt = oth[idx] - ref
    ok = np.abs(dt) <= tol
    shared = int(ok.sum()) - int(np.unique(idx[ok]).size)
    if not unique or shared == 0:
        return Match(np.where(ok, idx, -1).astype(np.int64), np.where(ok, dt, 0).astype(np.int64), 0)
    index = assign_one_to_one(ref, oth, tol)
    valid = index >= 0
    counts = np.bincount(idx[ok], minlength=oth.size)
    in_conflict = ok & (counts[idx] > 1)
    moved = valid & (index != idx)
    out_dt = np.where(valid, oth[np.clip(index, 0, None)] - ref, 0).astype(np.int64)
    return Match(index, out_dt, int(in_conflict.sum()), int(moved.sum()))


def assign_one_to_one(reference: npt.ArrayLike, other: npt.ArrayLike, tolerance_ns: int) -> I64:
    """The order-preserving one-to-one pairing within tolerance with the most pairs, then the least total
    |dt| (ties: the smaller partner indices). Returns the partner index per reference stamp (-1: none).

    Dynamic programming over the reference stamps; the state is the last partner used, kept as a
    Pareto frontier (a later partner is only worth keeping with a strictly better score) over the
    partners still within reach, so each step costs O(candidates^2): a handful for cameras of
    similar rates.
    """
    import bisect

    ref = np.asarray(reference, dtype=np.int64)
    oth = np.asarray(other, dtype=np.int64)
    tol = int(tolerance_ns)
    lo = np.searchsorted(oth, ref - tol, side="left")
    hi = np.searchsorted(oth, ref + tol, side="right")
    # frontier entries: (last partner, pairs, total |dt|, back-pointer chain (ref, partner, parent))
    frontier: list[tuple[int, int, int, Any]] = [(-1, 0, 0, None)]
    for i in np.flatnonzero(hi > lo).tolist():
        r = int(ref[i])
        # States whose last partner lies before every candidate left are alike from here on: keep the
        # best of them (the frontier's scores grow with its last partner: the last one below lo).
        lasts = [f[0] for f in frontier]
        cut = bisect.bisect_left(lasts, int(lo[i])) - 1
        if cut > 0:
            frontier, lasts = frontier[cut:], lasts[cut:]
        new = []
        for j in range(int(lo[i]), int(hi[i])):
            k = bisect.bisect_left(lasts, j) - 1  # the best state whose last partner is before j
            _, c, cost, node = frontier[k]
            new.append((j, c + 1, cost + abs(int(oth[j]) - r), (i, j, node)))
        merged = sorted([(f, 0) for f in frontier] + [(f, 1) for f in new],
                        key=lambda e: (e[0][0], -e[0][1], e[0][2], e[1]))
        frontier = []
        best: tuple[int, int] | None = None
        for f, _new in merged:
            score = (f[1], -f[2])
            if best is None or score > best:
                frontier.append(f)
                best = score
    index = np.full(ref.size, -1, dtype=np.int64)
    node = frontier[-1][3]
    while node is not None:
        i, j, node = node
        index[i] = j
    return index


# ----------------------------------------------------------------------------- joint sampling
@dataclass(frozen=True)
class Sampled:
    """Values sampled at the query stamps (NaN where refused)."""

    values: F64
    valid: B
    # The bracketing gap (later − earlier sample; 0 on an exact hit); -1 outside the stream.
    gap_ns: I64


def _bracket(t_src: I64, query: I64) -> tuple[I64, I64, B]:
    """Indices of the last sample <= t and the first sample >= t, and whether t lies inside the stream."""
    m = t_src.size
    right = np.searchsorted(t_src, query, side="right")  # first index with t_src > t
    left = np.searchsorted(t_src, query, side="left")  # first index with t_src >= t
    inside = (right > 0) & (left < m)
    lo = np.clip(right - 1, 0, m - 1).astype(np.int64)
    hi = np.clip(left, 0, m - 1).astype(np.int64)
    return lo, hi, inside


def sample_at(t_src: npt.ArrayLike, values: npt.ArrayLike, query: npt.ArrayLike, mode: SampleMode,
              max_gap_ns: int) -> Sampled:
    """Sample a (M, J) series with sorted, unique stamps at the query stamps (see the module rules)."""
    t = np.asarray(t_src, dtype=np.int64)
    v = np.asarray(values, dtype=np.float64)
    q = np.asarray(query, dtype=np.int64)
    n = q.size
    j = v.shape[1] if v.ndim == 2 else 0
    if t.size == 0:
        return Sampled(np.full((n, j), np.nan), np.zeros(n, bool), np.full(n, -1, np.int64))
    lo, hi, inside = _bracket(t, q)
    gap = np.where(inside, t[hi] - t[lo], -1).astype(np.int64)
    valid = inside & (gap <= int(max_gap_ns))
    if mode == "interpolate":
        span = (t[hi] - t[lo]).astype(np.float64)
        w = np.where(span > 0, (q - t[lo]).astype(np.float64) / np.where(span > 0, span, 1.0), 0.0)
        out = v[lo] + w[:, None] * (v[hi] - v[lo])
    elif mode == "previous":
        out = v[lo].copy()
    elif mode == "nearest":
        take_hi = (t[hi] - q) < (q - t[lo])
        out = np.where(take_hi[:, None], v[hi], v[lo])
    else:  # pragma: no cover - the config loader rejects other modes
        raise ValueError(f"unknown sampling mode {mode!r}")
    out[~valid] = np.nan
    return Sampled(out, valid, gap)


@dataclass(frozen=True)
class Held:
    """The sample in effect at each query stamp."""

    values: F64
    valid: B
    # Position of the sample in effect in the sorted series (-1 where none).
    index: I64


def hold_previous(t_src: npt.ArrayLike, values: npt.ArrayLike, query: npt.ArrayLike, max_age_ns: int) -> Held:
    """The latest sample at or before each query stamp; refused when none or older than ``max_age_ns``."""
    t = np.asarray(t_src, dtype=np.int64)
    v = np.asarray(values, dtype=np.float64)
    q = np.asarray(query, dtype=np.int64)
    n = q.size
    j = v.shape[1] if v.ndim == 2 else 0
    if t.size == 0:
        return Held(np.full((n, j), np.nan), np.zeros(n, bool), np.full(n, -1, np.int64))
    pos = np.searchsorted(t, q, side="right") - 1
    has = pos >= 0
    safe = np.clip(pos, 0, t.size - 1)
    valid = has & ((q - t[safe]) <= int(max_age_ns))
    out = v[safe].copy()
    out[~valid] = np.nan
    return Held(out, valid, np.where(valid, pos, -1).astype(np.int64))


@dataclass(frozen=True)
class Blocks:
    """Fixed-size blocks of raw samples between consecutive query stamps."""

    # (N, K, J) samples in (t_i, t_{i+1}], zero-padded.
    values: F64
    # (N, K) which slots hold a sample.
    mask: B
    # (N, K) the samples' stamps, 0 where padded.
    stamps_ns: I64
    # (N,) position of each block's first sample in the sorted series.
    start: I64
    # (N,) samples per block.
    count: I64

    @property
    def k(self) -> int:
        return int(self.mask.shape[1])


def blocks_between(t_src: npt.ArrayLike, values: npt.ArrayLike, query: npt.ArrayLike) -> Blocks:
    """For each sorted query stamp ``t_i`` the samples in ``(t_i, t_{i+1}]`` (the last block is empty)."""
    t = np.asarray(t_src, dtype=np.int64)
    v = np.asarray(values, dtype=np.float64)
    q = np.asarray(query, dtype=np.int64)
    n = q.size
    j = v.shape[1] if v.ndim == 2 else 0
    bounds = np.searchsorted(t, q, side="right").astype(np.int64)
    start = bounds
    stop = np.empty(n, np.int64)
    stop[:-1] = bounds[1:]
    if n:
        stop[-1] = bounds[-1]
    count = np.maximum(stop - start, 0)
    k = max(1, int(count.max()) if n else 1)
    slots = np.arange(k, dtype=np.int64)
    mask = slots[None, :] < count[:, None]
    if t.size:
        idx = np.clip(start[:, None] + slots[None, :], 0, t.size - 1)
        vals = np.where(mask[:, :, None], v[idx], 0.0)
        stamps = np.where(mask, t[idx], 0).astype(np.int64)
    else:
        vals = np.zeros((n, k, j))
        stamps = np.zeros((n, k), np.int64)
    return Blocks(vals, mask, stamps, start, count)


# ----------------------------------------------------------------------------- statistics
def offset_stats_ms(dt_ns: npt.ArrayLike) -> dict[str, float | None]:
    """Mean / p95 / max of |dt| in milliseconds (None when empty), rounded to microseconds."""
    d = np.abs(np.asarray(dt_ns, dtype=np.float64)) / 1e6
    if d.size == 0:
        return {"mean": None, "p95": None, "max": None}
    return {
        "mean": round(float(d.mean()), 3),
        "p95": round(float(np.percentile(d, 95)), 3),
        "max": round(float(d.max()), 3),
    }


def rate_hz(sorted_stamps: npt.ArrayLike) -> float | None:
    """The rate from the median period (None with fewer than two stamps)."""
    p = median_period_ns(sorted_stamps)
    return round(1e9 / p, 3) if p > 0 else None
