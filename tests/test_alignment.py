"""Property tests of the pure alignment rules over random rates, phases, jitter, drops and gaps.

Each test draws a scenario (hypothesis picks the rate, phase, jitter bound and a seed for numpy's
generator) and checks the rule against a brute-force oracle or against the scenario's known truth.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from annotator import alignment as al

SETTINGS = settings(max_examples=60, deadline=None)
EPOCH = 1_700_000_000_000_000_000  # Unix-epoch-sized stamps: int64 arithmetic must stay exact


def stream(rng: np.random.Generator, n: int, period: int, phase: int, jitter: int) -> np.ndarray:
    """n stamps at a fixed period with a phase and uniform jitter in [-jitter, jitter]."""
    j = rng.integers(-jitter, jitter + 1, size=n) if jitter else np.zeros(n, np.int64)
    return (EPOCH + phase + np.arange(n, dtype=np.int64) * period + j).astype(np.int64)


def drop(rng: np.random.Generator, n: int, fraction: float, keep_ends: bool = True) -> np.ndarray:
    """A boolean mask of kept frames."""
    keep = rng.random(n) >= fraction
    if keep_ends:
        keep[0] = keep[-1] = True
    return keep


# ----------------------------------------------------------------------------- nearest matching
@SETTINGS
@given(
    seed=st.integers(0, 2**32 - 1),
    n_ref=st.integers(0, 60),
    n_other=st.integers(0, 60),
    span=st.integers(10, 10_000),
    tol=st.integers(0, 2_000),
)
def test_match_nearest_agrees_with_brute_force(seed: int, n_ref: int, n_other: int, span: int, tol: int) -> None:
    rng = np.random.default_rng(seed)
    ref = np.sort(rng.choice(span * 10, size=min(n_ref, span * 10), replace=False)).astype(np.int64) + EPOCH
    other = np.sort(rng.choice(span * 10, size=min(n_other, span * 10), replace=False)).astype(np.int64) + EPOCH
    m = al.match_nearest(ref, other, tol)
    assert m.index.shape == ref.shape and m.dt_ns.shape == ref.shape
    used = m.index[m.valid]
    assert len(set(used.tolist())) == used.size, "a partner was used twice"
    valid = m.valid
    assert (np.abs(m.dt_ns[valid]) <= tol).all() and (m.dt_ns[~valid] == 0).all()
    assert (m.dt_ns[valid] == other[m.index[valid]] - ref[valid]).all()
    assert (np.diff(m.index[valid]) > 0).all(), "the pairing must keep the order of both streams"
    if other.size == 0:
        assert not valid.any()
        return
    d = np.abs(other[None, :] - ref[:, None])
    nearest = d.argmin(axis=1)  # ties: the earlier partner
    within = d[np.arange(ref.size), nearest] <= tol
    if len(set(nearest[within].tolist())) == int(within.sum()):
        # No partner is anybody else's nearest too: exactly the nearest pairing.
        assert (m.index == np.where(within, nearest, -1)).all()
        assert m.conflicts == 0
    else:
        assert m.conflicts > 0
    # Most pairs within tolerance, then least total |dt|: an O(N*M) table over all order-keeping
    # one-to-one pairings (crossing pairings are never better in one dimension).
    best = [[(0, 0)] * (other.size + 1) for _ in range(ref.size + 1)]
    for i in range(1, ref.size + 1):
        for j in range(1, other.size + 1):
            cands = [best[i - 1][j], best[i][j - 1]]
            if d[i - 1, j - 1] <= tol:
                c, neg = best[i - 1][j - 1]
                cands.append((c + 1, neg - int(d[i - 1, j - 1])))
            best[i][j] = max(cands)
    assert (int(valid.sum()), -int(np.abs(m.dt_ns).sum())) == best[ref.size][other.size]


@SETTINGS
@given(
    seed=st.integers(0, 2**32 - 1),
    rate=st.floats(5.0, 120.0),
    n=st.integers(10, 200),
    phase_frac=st.floats(-0.25, 0.25),
    jitter_frac=st.floats(0.0, 0.05),
    drop_frac=st.floats(0.0, 0.3),
)
def test_cameras_rendered_together_pair_by_render(seed: int, rate: float, n: int, phase_frac: float,
                                                  jitter_frac: float, drop_frac: float) -> None:
    """Two cameras rendered at the same instants (one with a phase error and drops): frame i pairs with
    the other camera's render i, and every dropped render leaves its reference frame unmatched."""
    rng = np.random.default_rng(seed)
    period = int(1e9 / rate)
    jitter = int(jitter_frac * period)
    ref_keep = drop(rng, n, drop_frac / 3)
    ref_render = np.flatnonzero(ref_keep)
    ref = stream(rng, n, period, 0, jitter)[ref_keep]
    other_keep = drop(rng, n, drop_frac, keep_ends=False)
    other_render = np.flatnonzero(other_keep)
    other = stream(rng, n, period, int(phase_frac * period), jitter)[other_keep]
    tol = al.median_period_ns(ref) // 2
    m = al.match_nearest(ref, other, tol)
    for i, render in enumerate(ref_render):
        if other_keep[render]:
            assert m.valid[i] and other_render[m.index[i]] == render
        else:
            assert not m.valid[i], "a frame whose partner was dropped was paired with another render"


# ----------------------------------------------------------------------------- joint sampling
def joint_stream(seed: int, rate: float, n: int, jitter_frac: float, n_holes: int) -> tuple[np.ndarray, int]:
    rng = np.random.default_rng(seed)
    period = int(1e9 / rate)
    t = stream(rng, n, period, int(rng.integers(0, period)), int(jitter_frac * period))
    keep = np.ones(n, dtype=bool)
    for _ in range(n_holes):  # holes of several samples: gaps the sampler must refuse
        start = int(rng.integers(1, max(2, n - 5)))
        keep[start : start + int(rng.integers(1, 6))] = False
    return t[keep], period


@SETTINGS
@given(
    seed=st.integers(0, 2**32 - 1),
    rate=st.floats(50.0, 500.0),
    n=st.integers(2, 300),
    jitter_frac=st.floats(0.0, 0.3),
    n_holes=st.integers(0, 4),
    gap_periods=st.floats(1.0, 4.0),
    mode=st.sampled_from(["interpolate", "previous", "nearest"]),
)
def test_sample_at_modes(seed: int, rate: float, n: int, jitter_frac: float, n_holes: int, gap_periods: float,
                         mode: al.SampleMode) -> None:
    t, period = joint_stream(seed, rate, n, jitter_frac, n_holes)
    rng = np.random.default_rng(seed + 1)
    slope = rng.normal(size=3)
    values = (t - EPOCH)[:, None].astype(np.float64) * 1e-9 * slope[None, :] + rng.normal(size=3)[None, :]
    # Queries inside, outside and exactly on samples.
    q = np.concatenate([
        rng.integers(t[0] - 3 * period, t[-1] + 3 * period, size=50),
        t[rng.integers(0, t.size, size=5)],
    ]).astype(np.int64)
    max_gap = int(gap_periods * period)
    s = al.sample_at(t, values, q, mode, max_gap)
    for i, qi in enumerate(q):
        before, after = t[t <= qi], t[t >= qi]
        inside = before.size > 0 and after.size > 0
        gap = int(after[0] - before[-1]) if inside else -1
        assert s.gap_ns[i] == gap
        assert s.valid[i] == (inside and gap <= max_gap)
        if not s.valid[i]:
            assert np.isnan(s.values[i]).all()
            continue
        lo, hi = int(np.flatnonzero(t == before[-1])[0]), int(np.flatnonzero(t == after[0])[0])
        if mode == "interpolate":  # linear in time: interpolation is exact
            expect = (qi - EPOCH) * 1e-9 * slope + values[0] - (t[0] - EPOCH) * 1e-9 * slope
            np.testing.assert_allclose(s.values[i], expect, rtol=0, atol=1e-9)
        elif mode == "previous":
            np.testing.assert_array_equal(s.values[i], values[lo])
        else:
            pick = hi if (t[hi] - qi) < (qi - t[lo]) else lo
            np.testing.assert_array_equal(s.values[i], values[pick])


@SETTINGS
@given(
    seed=st.integers(0, 2**32 - 1),
    rate=st.floats(50.0, 500.0),
    n=st.integers(1, 200),
    n_holes=st.integers(0, 3),
    age_periods=st.floats(0.5, 3.0),
)
def test_hold_previous(seed: int, rate: float, n: int, n_holes: int, age_periods: float) -> None:
    t, period = joint_stream(seed, rate, n, 0.2, n_holes)
    rng = np.random.default_rng(seed)
    values = rng.normal(size=(t.size, 2))
    q = np.sort(rng.integers(t[0] - 2 * period, t[-1] + 4 * period, size=40)).astype(np.int64)
    max_age = int(age_periods * period)
    h = al.hold_previous(t, values, q, max_age)
    for i, qi in enumerate(q):
        before = np.flatnonzero(t <= qi)
        ok = before.size > 0 and qi - t[before[-1]] <= max_age
        assert h.valid[i] == ok
        if ok:
            assert h.index[i] == before[-1]
            np.testing.assert_array_equal(h.values[i], values[before[-1]])
        else:
            assert h.index[i] == -1 and np.isnan(h.values[i]).all()


@SETTINGS
@given(
    seed=st.integers(0, 2**32 - 1),
    cam_rate=st.floats(10.0, 60.0),
    ctl_rate=st.floats(60.0, 400.0),
    seconds=st.floats(0.2, 3.0),
    n_holes=st.integers(0, 3),
)
def test_blocks_hold_exactly_the_samples_between_frames(seed: int, cam_rate: float, ctl_rate: float,
                                                        seconds: float, n_holes: int) -> None:
    rng = np.random.default_rng(seed)
    n_cam = max(2, int(seconds * cam_rate))
    frames = np.unique(stream(rng, n_cam, int(1e9 / cam_rate), 0, int(0.1e9 / cam_rate)))
    t, _ = joint_stream(seed, ctl_rate, max(2, int(seconds * ctl_rate) + 20), 0.2, n_holes)
    t = t - int(10e9 / ctl_rate)  # the control stream starts before the first frame
    values = rng.normal(size=(t.size, 3))
    b = al.blocks_between(t, values, frames)
    assert b.values.shape == (frames.size, b.k, 3) and b.mask.shape == (frames.size, b.k)
    assert b.k == max(1, int(b.count.max()))
    for i in range(frames.size):
        lo = frames[i]
        hi = frames[i + 1] if i + 1 < frames.size else frames[i]
        expect = np.flatnonzero((t > lo) & (t <= hi))
        got = b.stamps_ns[i][b.mask[i]]
        np.testing.assert_array_equal(got, t[expect])
        np.testing.assert_array_equal(b.values[i][b.mask[i]], values[expect])
        assert (b.values[i][~b.mask[i]] == 0).all() and (b.stamps_ns[i][~b.mask[i]] == 0).all()
    # Together the blocks hold every sample in (first frame, last frame], once.
    all_stamps = b.stamps_ns[b.mask]
    np.testing.assert_array_equal(all_stamps, t[(t > frames[0]) & (t <= frames[-1])])


# ----------------------------------------------------------------------------- stamps and drops
@SETTINGS
@given(
    seed=st.integers(0, 2**32 - 1),
    rate=st.floats(5.0, 200.0),
    n=st.integers(20, 300),
    drop_frac=st.floats(0.0, 0.3),
)
def test_estimate_dropped_counts_interior_drops(seed: int, rate: float, n: int, drop_frac: float) -> None:
    rng = np.random.default_rng(seed)
    period = int(1e9 / rate)
    keep = drop(rng, n, drop_frac)
    # No run of more than 3 consecutive drops (a longer hole is a gap, not a count to estimate exactly).
    run = 0
    for i in range(n):
        run = run + 1 if not keep[i] else 0
        if run > 3:
            keep[i], run = True, 0
    kept = np.flatnonzero(keep)
    # The period is the median gap: the estimate holds while most gaps are a single period.
    assume(np.count_nonzero(np.diff(kept) == 1) > (kept.size - 1) / 2)
    t = stream(rng, n, period, 0, int(0.02 * period))[keep]
    assert al.estimate_dropped(t) == int(np.count_nonzero(~keep))
    assert al.rate_hz(t) == pytest.approx(rate, rel=0.05)


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(2, 100))
def test_sort_order_and_duplicates(seed: int, n: int) -> None:
    rng = np.random.default_rng(seed)
    s = rng.integers(0, 50, size=n).astype(np.int64) + EPOCH
    order, out_of_order = al.sort_order(s)
    assert (np.diff(s[order]) >= 0).all()
    assert out_of_order == sum(1 for i in range(n) if s[i] < s[:i + 1].max())
    dup = al.first_duplicate(s[order])
    has_dup = len(set(s.tolist())) < n
    assert (dup is not None) == has_dup
    bad = al.first_non_increasing(s)
    expect = next((i for i in range(1, n) if s[i] <= s[i - 1]), None)
    assert bad == expect


def test_offset_stats_and_rate_of_empty_streams() -> None:
    assert al.offset_stats_ms(np.zeros(0)) == {"mean": None, "p95": None, "max": None}
    assert al.offset_stats_ms(np.array([-2_000_000, 1_000_000])) == {"mean": 1.5, "p95": 1.95, "max": 2.0}
    assert al.rate_hz(np.array([EPOCH])) is None
    assert al.estimate_dropped(np.array([EPOCH])) == 0
    m = al.match_nearest(np.array([EPOCH]), np.zeros(0, np.int64), 10)
    assert not m.valid.any()


def test_a_shared_nearest_is_resolved_one_to_one() -> None:
    # Frames at 0 and 10 ns both have 5 as nearest (for 10 a tie: the earlier partner); one to one,
    # 0 keeps 5 and 10 takes 15 (both 5 ns away).
    m = al.match_nearest(np.array([0, 10]), np.array([5, 15]), 6)
    assert m.index.tolist() == [0, 1] and m.dt_ns.tolist() == [5, 5]
    assert (m.conflicts, m.reassigned) == (2, 1)
    # With 17 beyond tolerance one frame stays unmatched, never paired with a far message.
    m = al.match_nearest(np.array([0, 10]), np.array([5, 17]), 6)
    assert m.index.tolist() == [0, -1] and (m.conflicts, m.reassigned) == (2, 0)
    # A camera half a period out of phase, one frame (250) dropped: the nearest pairing would use 150
    # twice and lose a frame; one to one, every frame takes the message on its left: none is lost.
    m = al.match_nearest(np.arange(6) * 100, np.array([-50, 50, 150, 350, 450, 550]), 50)
    assert m.index.tolist() == [0, 1, 2, 3, 4, 5] and m.dt_ns.tolist() == [-50, -50, -50, 50, 50, 50]
