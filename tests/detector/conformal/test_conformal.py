"""Conformal calibrators: finite-sample coverage, closed forms, state round trips, errors.

Coverage tests use many independent synthetic draws from a heteroscedastic
model whose raw quantiles are deliberately miscalibrated (too narrow in some
coordinates, too wide in others), and compare the Monte-Carlo mean coverage
with the theory's bounds widened by 3 standard errors of that mean, computed
from the repetitions themselves.
"""

from __future__ import annotations

import io
import math
import warnings
from fractions import Fraction
from typing import Literal

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from detector.conformal.calibrators import (
    AdaptiveConformal,
    BoxwiseCQR,
    CoordinateCQR,
    MondrianCQR,
    NormalizedCQR,
    NotFittedError,
    SmallCalibrationSetWarning,
    aci_error_bound,
    conformal_bounds,
    conformal_quantile,
    conformal_rank,
    cqr_scores,
    load_calibrator,
    min_calibration_size,
    nmi_bin_edges,
)

ALPHA = 0.1
Z90 = 1.6448536269514722  # standard normal 0.95 quantile


def _mc_tolerance(per_rep: np.ndarray, axis: int = 0) -> np.ndarray:
    """3 standard errors of the mean of independent per-repetition values."""
    return 3.0 * per_rep.std(axis=axis, ddof=1) / math.sqrt(per_rep.shape[axis])


def _heteroscedastic(
    rng: np.random.Generator, shape: tuple[int, ...], width_factor: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x ~ U(0, 1), y = 2x + (0.1 + x) eps; raw 90% quantiles that assume a constant sigma.

    ``width_factor`` (broadcast over the last axis) makes some raw intervals
    too narrow and some too wide.
    """
    x = rng.uniform(size=shape)
    y = 2.0 * x + (0.1 + x) * rng.standard_normal(shape)
    half = Z90 * 0.6 * width_factor
    return 2.0 * x - half, 2.0 * x + half, y


# --------------------------------------------------------------------------- #
# Closed forms and small properties
# --------------------------------------------------------------------------- #


def test_rank_survives_floating_point_products() -> None:
    # (9 + 1)(1 - 0.7) is 3.0000000000000004 in floating point; the rank is 3.
    assert int(conformal_rank(9, 0.7)) == 3
    assert int(conformal_rank(19, 0.95)) == 1
    assert int(conformal_rank(9, 0.1)) == 9
    assert int(conformal_rank(100, 0.1)) == 91


@settings(max_examples=200, deadline=None)
@given(n=st.integers(1, 500), percent=st.integers(1, 99))
def test_rank_matches_exact_rational_arithmetic(n: int, percent: int) -> None:
    exact = math.ceil((n + 1) * (1 - Fraction(percent, 100)))
    assert int(conformal_rank(n, percent / 100)) == exact


@pytest.mark.parametrize(("alpha", "n_min"), [(0.1, 9), (0.05, 19), (0.3, 3), (0.5, 1), (0.7, 1)])
def test_min_calibration_size_is_the_finite_quantile_boundary(alpha: float, n_min: int) -> None:
    assert min_calibration_size(alpha) == n_min
    assert int(conformal_rank(n_min, alpha)) <= n_min
    if n_min > 1:
        assert int(conformal_rank(n_min - 1, alpha)) > n_min - 1


def test_coordinate_quantile_is_the_order_statistic() -> None:
    # Scores are y itself (zero-width raw intervals at 0): 1, 2, ..., 10.
    y = np.arange(1.0, 11.0)[:, None] * np.array([[1.0, 2.0]])
    zeros = np.zeros_like(y)
    # alpha = 0.1: k = ceil(11 * 0.9) = 10 -> the largest; alpha = 0.2: k = ceil(8.8) = 9.
    np.testing.assert_array_equal(CoordinateCQR(0.1).fit(zeros, zeros, y).q_, [10.0, 20.0])
    np.testing.assert_array_equal(CoordinateCQR(0.2).fit(zeros, zeros, y).q_, [9.0, 18.0])
    lo, hi = CoordinateCQR(0.2).fit(zeros, zeros, y).apply(zeros[:1] - 1.0, zeros[:1] + 1.0)
    np.testing.assert_array_equal(lo, [[-10.0, -19.0]])
    np.testing.assert_array_equal(hi, [[10.0, 19.0]])


def test_cqr_score_sign_and_magnitude() -> None:
    lo, hi = np.array([0.0, 0.0, 0.0]), np.array([1.0, 1.0, 1.0])
    np.testing.assert_allclose(cqr_scores(lo, hi, np.array([0.25, -2.0, 4.0])), [-0.25, 2.0, 3.0])


def test_boxwise_quantile_closed_form() -> None:
    # Raw intervals [-1, 1] in coordinate 0 and [-2, 2] in coordinate 1: w = (2, 4).
    lower = np.tile([-1.0, -2.0], (10, 1))
    upper = -lower
    y = np.zeros((10, 2))
    y[:, 0] = np.arange(1, 11) * 0.1  # scores (y - 1) / 2 < 0 in coordinate 0
    y[:, 1] = 2.0 + np.arange(1, 11)  # scores 1..10 / 4 dominate the max
    cal = BoxwiseCQR(alpha=0.2).fit(lower, upper, y)
    np.testing.assert_array_equal(cal.scale_, [2.0, 4.0])
    assert cal.q_ == pytest.approx(9.0 / 4.0)  # k = ceil(11 * 0.8) = 9
    lo, hi = cal.apply(lower[:1], upper[:1])
    np.testing.assert_allclose(lo, [[-1.0 - 4.5, -2.0 - 9.0]])
    np.testing.assert_allclose(hi, [[1.0 + 4.5, 2.0 + 9.0]])


@settings(max_examples=50, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(9, 60),
    alpha=st.floats(0.05, 0.5),
)
def test_in_sample_coverage_is_at_least_rank_over_n(seed: int, n: int, alpha: float) -> None:
    rng = np.random.default_rng(seed)
    lower, upper, y = _heteroscedastic(rng, (n, 4), np.array([0.3, 1.0, 2.0, 0.05]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SmallCalibrationSetWarning)
        cal = CoordinateCQR(alpha).fit(lower, upper, y)
    lo, hi = cal.apply(lower, upper)
    covered = np.mean((y >= lo) & (y <= hi), axis=0)
    # At least the k smallest scores are inside (all of them when k > n and the
    # bounds are infinite), less one: the k-th lies on the boundary, where the
    # rounding of lo - q may leave it out by an ulp.
    k = int(conformal_rank(n, alpha))
    assert np.all(covered >= (min(k, n) - 1) / n)
    assert np.all(lo <= hi)


def test_negative_offsets_never_cross_and_empty_sets_collapse_to_midpoints() -> None:
    lower, upper = np.array([[0.0, 0.0]]), np.array([[1.0, 4.0]])
    lo, hi = conformal_bounds(lower, upper, np.array([-1.0, -1.0]))
    np.testing.assert_array_equal(lo, [[0.5, 1.0]])
    np.testing.assert_array_equal(hi, [[0.5, 3.0]])
    lo, hi = conformal_bounds(lower, upper, -np.inf)
    np.testing.assert_array_equal(lo, hi)
    np.testing.assert_array_equal(lo, [[0.5, 2.0]])
    lo, hi = conformal_bounds(lower, upper, np.inf)
    assert np.all(np.isneginf(lo)) and np.all(np.isposinf(hi))


def test_shapes_come_back_as_given() -> None:
    rng = np.random.default_rng(1)
    lower, upper, y = _heteroscedastic(rng, (50, 8, 3), np.ones(3))
    flat = [a.reshape(50, 24) for a in (lower, upper, y)]
    for make in (CoordinateCQR, BoxwiseCQR):
        boxed = make().fit(lower, upper, y).apply(lower[:4], upper[:4])
        plain = make().fit(*flat).apply(flat[0][:4], flat[1][:4])
        assert boxed[0].shape == (4, 8, 3)
        np.testing.assert_array_equal(boxed[0].reshape(4, 24), plain[0])
        np.testing.assert_array_equal(boxed[1].reshape(4, 24), plain[1])
        empty = make().fit(lower, upper, y).apply(np.zeros((0, 8, 3)), np.zeros((0, 8, 3)))
        assert empty[0].shape == (0, 8, 3) and empty[1].shape == (0, 8, 3)


# --------------------------------------------------------------------------- #
# Coverage on synthetic exchangeable draws
# --------------------------------------------------------------------------- #


def test_coordinate_cqr_coverage_lies_in_the_finite_sample_band() -> None:
    rng = np.random.default_rng(2024)
    n, n_test, reps, d = 100, 20, 2000, 24
    factor = np.tile(np.linspace(0.4, 2.0, d), reps)  # column j = rep j // d, coordinate j % d
    # Each column of the (n, reps * d) arrays is an independent calibration
    # problem, so one fit runs all 2000 repetitions at once.
    lower, upper, y = _heteroscedastic(rng, (n + n_test, reps * d), factor)
    cal = CoordinateCQR(ALPHA).fit(lower[:n], upper[:n], y[:n])
    lo, hi = cal.apply(lower[n:], upper[n:])
    hit = (y[n:] >= lo) & (y[n:] <= hi)
    per_rep = hit.mean(axis=0).reshape(reps, d)  # (reps, d) test coverage per repetition

    raw = ((y[n:] >= lower[n:]) & (y[n:] <= upper[n:])).mean(axis=0).reshape(reps, d).mean(0)
    assert raw.min() < 0.75 and raw.max() > 0.97  # the raw quantiles are really off

    mean, tol = per_rep.mean(axis=0), _mc_tolerance(per_rep)
    assert np.all(tol < 0.006)
    assert np.all(mean >= 1 - ALPHA - tol)
    assert np.all(mean <= 1 - ALPHA + 1 / (n + 1) + tol)
    # Pooled over coordinates the Monte-Carlo error is small enough to see
    # the exact value k / (n + 1) = 91 / 101 of continuous scores.
    pooled, pooled_tol = per_rep.mean(), float(_mc_tolerance(per_rep.reshape(-1)))
    assert abs(pooled - 91 / 101) < pooled_tol


def _boxwise_draws(
    rng: np.random.Generator, reps: int, n: int, n_test: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    factor = np.tile(np.linspace(0.5, 1.5, 3), 8)
    lower, upper, y = _heteroscedastic(rng, (reps, n + n_test, 24), factor)
    shape = (reps, n + n_test, 8, 3)
    return lower.reshape(shape), upper.reshape(shape), y.reshape(shape)


def test_boxwise_cqr_covers_whole_boxes_simultaneously() -> None:
    rng = np.random.default_rng(7)
    reps, n, n_test = 1000, 200, 20
    lower, upper, y = _boxwise_draws(rng, reps, n, n_test)
    simultaneous = np.empty(reps)
    per_coordinate = np.empty(reps)
    coordinatewise_simultaneous = np.empty(reps)
    for r in range(reps):
        box = BoxwiseCQR(ALPHA).fit(lower[r, :n], upper[r, :n], y[r, :n])
        lo, hi = box.apply(lower[r, n:], upper[r, n:])
        inside = (y[r, n:] >= lo) & (y[r, n:] <= hi)  # (n_test, 8, 3)
        simultaneous[r] = inside.all(axis=(1, 2)).mean()
        per_coordinate[r] = inside.mean()
        coord = CoordinateCQR(ALPHA).fit(lower[r, :n], upper[r, :n], y[r, :n])
        lo, hi = coord.apply(lower[r, n:], upper[r, n:])
        coordinatewise_simultaneous[r] = ((y[r, n:] >= lo) & (y[r, n:] <= hi)).all((1, 2)).mean()
    tol = float(_mc_tolerance(simultaneous))
    assert tol < 0.01
    assert simultaneous.mean() >= 1 - ALPHA - tol
    assert simultaneous.mean() <= 1 - ALPHA + 1 / (n + 1) + tol
    assert per_coordinate.mean() > simultaneous.mean() + 0.05
    # Per-coordinate calibration does not cover boxes: 24 separate 90% bands.
    assert coordinatewise_simultaneous.mean() < 0.5


def _interval_score(lo: np.ndarray, hi: np.ndarray, y: np.ndarray, alpha: float) -> np.ndarray:
    """Gneiting & Raftery's interval score, elementwise (lower is better)."""
    return (hi - lo) + (2.0 / alpha) * (np.maximum(lo - y, 0.0) + np.maximum(y - hi, 0.0))


def _width_predicts_error(
    rng: np.random.Generator, shape: tuple[int, ...]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per object a spread sigma ~ U(0.05, 1.5) shared by its coordinates; y = sigma eps.

    The raw intervals are +-0.5 sigma: too narrow by a common factor, but their
    width ranks the errors, which is what normalised CQR uses.
    """
    sigma = rng.uniform(0.05, 1.5, size=shape[:-1] + (1,))
    y = sigma * rng.standard_normal(shape)
    half = np.broadcast_to(0.5 * sigma, shape)
    return -half, half.copy(), y


def test_normalized_quantile_closed_form() -> None:
    # Widths 2, 4, 1 (floor 0.5 does not bite); errors 1 above, 2 below, 0.5 above.
    lower = np.array([[-1.0], [-2.0], [-0.5]])
    upper = -lower
    y = np.array([[2.0], [-4.0], [0.5]])
    box = NormalizedCQR(alpha=0.25, scale_floor=0.5).fit(lower, upper, y)
    # Scores 1/2, 2/4, 0/1; rank ceil(4 * 0.75) = 3 of 3 -> q = 0.5.
    np.testing.assert_allclose(box.scores(lower, upper, y), [0.5, 0.5, 0.0])
    assert box.q_ is not None and box.q_.tolist() == [0.5]
    lo, hi = box.apply(np.array([[-1.0], [-0.1]]), np.array([[1.0], [0.1]]))
    # Width 2 -> +-1 more; width 0.2 floored to 0.5 -> +-0.25 more.
    np.testing.assert_allclose(lo[:, 0], [-2.0, -0.35])
    np.testing.assert_allclose(hi[:, 0], [2.0, 0.35])


@pytest.mark.parametrize("mode", ["boxwise", "coordinate"])
def test_normalized_cqr_coverage_lies_in_the_finite_sample_band(
    mode: Literal["coordinate", "boxwise"],
) -> None:
    rng = np.random.default_rng(31)
    reps, n, n_test = 600, 150, 20
    lower, upper, y = _width_predicts_error(rng, (reps, n + n_test, 24))
    covered = np.empty(reps)
    for r in range(reps):
        cal = NormalizedCQR(ALPHA, mode=mode).fit(lower[r, :n], upper[r, :n], y[r, :n])
        lo, hi = cal.apply(lower[r, n:], upper[r, n:])
        inside = (y[r, n:] >= lo) & (y[r, n:] <= hi)
        covered[r] = inside.all(axis=1).mean() if mode == "boxwise" else inside.mean()
    raw = ((y >= lower) & (y <= upper)).mean()
    assert raw < 0.5  # the raw intervals are far too narrow
    tol = float(_mc_tolerance(covered))
    assert tol < 0.012
    assert covered.mean() >= 1 - ALPHA - tol
    assert covered.mean() <= 1 - ALPHA + 1 / (n + 1) + tol


def test_normalized_cqr_is_narrower_than_fixed_scale_boxwise_at_equal_coverage() -> None:
    rng = np.random.default_rng(32)
    reps, n, n_test = 200, 200, 50
    lower, upper, y = _width_predicts_error(rng, (reps, n + n_test, 24))
    figures: dict[str, list[list[float]]] = {"normalized": [], "boxwise": []}
    for r in range(reps):
        normalized = NormalizedCQR(ALPHA, scale_floor=0.01)
        for name, cal in (("normalized", normalized), ("boxwise", BoxwiseCQR(ALPHA))):
            cal.fit(lower[r, :n], upper[r, :n], y[r, :n])
            lo, hi = cal.apply(lower[r, n:], upper[r, n:])
            yt = y[r, n:]
            figures[name].append(
                [
                    ((yt >= lo) & (yt <= hi)).all(axis=1).mean(),
                    (hi - lo).mean(),
                    _interval_score(lo, hi, yt, ALPHA).mean(),
                ]
            )
    norm, fixed = np.asarray(figures["normalized"]), np.asarray(figures["boxwise"])
    # Both cover whole boxes at the level (equal coverage within Monte-Carlo error) ...
    for per_rep in (norm[:, 0], fixed[:, 0]):
        tol = float(_mc_tolerance(per_rep))
        assert 1 - ALPHA - tol <= per_rep.mean() <= 1 - ALPHA + 1 / (n + 1) + tol
    # ... but the fixed scale pays the worst objects' correction on every object.
    assert norm[:, 1].mean() < 0.8 * fixed[:, 1].mean()
    assert norm[:, 2].mean() < 0.8 * fixed[:, 2].mean()


@pytest.mark.parametrize("mode", ["coordinate", "boxwise"])
def test_mondrian_coverage_holds_in_every_nmi_bin(mode: str) -> None:
    rng = np.random.default_rng(11)
    reps, n, n_test, d = 400, 400, 200, 3
    edges = (0.25, 0.5, 0.75)
    nmi = rng.uniform(-0.2, 1.2, size=(reps, n + n_test))  # raw NMI leaves [0, 1]
    sigma = 0.2 + 1.5 * (1.0 - np.clip(nmi, 0.0, 1.0))  # low NMI, large errors
    y = sigma[..., None] * rng.standard_normal((reps, n + n_test, d))
    lower, upper = np.full_like(y, -0.8), np.full_like(y, 0.8)  # blind to NMI

    per_bin = np.full((reps, 4), np.nan)
    pooled_per_bin = np.full((reps, 4), np.nan)
    width = np.full((reps, 4), np.nan)
    inverse_count = np.zeros((reps, 4))
    for r in range(reps):
        cal = MondrianCQR(ALPHA, bin_edges=edges, mode=mode)  # type: ignore[arg-type]
        cal.fit(lower[r, :n], upper[r, :n], y[r, :n], nmi[r, :n])
        assert cal.counts_ is not None
        inverse_count[r] = 1.0 / (cal.counts_ + 1)
        lo, hi = cal.apply(lower[r, n:], upper[r, n:], nmi[r, n:])
        pooled = CoordinateCQR(ALPHA).fit(lower[r, :n], upper[r, :n], y[r, :n])
        plo, phi = pooled.apply(lower[r, n:], upper[r, n:])
        bins = cal.bin_index(nmi[r, n:])
        target = y[r, n:]
        # Box-wise mode promises all coordinates at once, coordinate mode each one.
        n_joint = d if mode == "boxwise" else 1
        inside = np.asarray(((target >= lo) & (target <= hi)).reshape(n_test, -1, n_joint))
        inside = np.asarray(inside.all(axis=2))
        inside_pooled = np.asarray(((target >= plo) & (target <= phi)).reshape(n_test, -1, n_joint))
        inside_pooled = np.asarray(inside_pooled.all(axis=2))
        for b in range(4):
            if np.any(bins == b):
                per_bin[r, b] = inside[bins == b].mean()
                pooled_per_bin[r, b] = inside_pooled[bins == b].mean()
                width[r, b] = (hi - lo)[bins == b].mean()
    assert not np.isnan(per_bin).any()
    mean, tol = per_bin.mean(axis=0), _mc_tolerance(per_bin)
    assert np.all(tol < 0.012)
    assert np.all(mean >= 1 - ALPHA - tol)
    assert np.all(mean <= 1 - ALPHA + inverse_count.mean(axis=0) + tol)
    # Pooled calibration under-covers the low-NMI bin and over-covers the high one.
    pooled_mean = pooled_per_bin.mean(axis=0)
    assert pooled_mean[0] < 1 - ALPHA - 0.05 and pooled_mean[3] > 1 - ALPHA + 0.05
    mean_width = width.mean(axis=0)
    assert np.all(np.diff(mean_width) < 0)  # bounds narrow as NMI grows


def _shift_stream(
    rng: np.random.Generator, n_steps: int, d: int = 3
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One object per step; the noise scale doubles halfway through the stream."""
    sigma = np.where(np.arange(n_steps) < n_steps // 2, 0.5, 1.0)[:, None, None]
    y = sigma * rng.standard_normal((n_steps, 1, d))
    return np.full_like(y, -0.8), np.full_like(y, 0.8), y


@pytest.mark.parametrize("window", [0, 300])
def test_aci_long_run_error_converges_to_alpha_under_shift(window: int) -> None:
    rng = np.random.default_rng(5)
    n_cal, n_steps, gamma = 200, 8000, 0.005
    cal_y = 0.5 * rng.standard_normal((n_cal, 3))
    cal_lo, cal_hi = np.full_like(cal_y, -0.8), np.full_like(cal_y, 0.8)
    lower, upper, y = _shift_stream(rng, n_steps)

    aci = AdaptiveConformal(ALPHA, gamma=gamma, window=window).fit(cal_lo, cal_hi, cal_y)
    fixed = BoxwiseCQR(ALPHA).fit(cal_lo, cal_hi, cal_y)
    alphas = np.empty(n_steps)
    fixed_err = np.empty(n_steps)
    aci_err = np.empty(n_steps)
    for t in range(n_steps):
        aci_err[t] = 1.0 - aci.observe(lower[t], upper[t], y[t]).mean()
        alphas[t] = aci.alpha_t
        lo, hi = fixed.apply(lower[t], upper[t])
        fixed_err[t] = 1.0 - np.all((y[t] >= lo) & (y[t] <= hi))

    bound = aci_error_bound(ALPHA, gamma, n_steps)
    assert bound < 0.025
    assert aci.n_steps == n_steps
    assert aci.error_rate == pytest.approx(aci_err.mean())
    assert abs(aci.error_rate - ALPHA) <= bound
    # After the shift alone, ACI still tracks alpha (same argument over T/2 steps,
    # with |alpha_T - alpha_T/2| <= 1 + 2 gamma).
    half = n_steps // 2
    assert abs(aci_err[half:].mean() - ALPHA) <= (1 + 2 * gamma) / (gamma * half)
    assert np.all(alphas >= -gamma) and np.all(alphas <= 1 + gamma)
    # Fixed split conformal is right before the shift (3 sd of its error rate:
    # calibration sqrt(a(1 - a)/(n + 2)) and stream sqrt(a(1 - a)/half) combined)
    # and far off after it.
    sd = math.sqrt(ALPHA * (1 - ALPHA) * (1 / (n_cal + 2) + 1 / half))
    assert abs(fixed_err[:half].mean() - ALPHA) < 3 * sd
    assert fixed_err.mean() > ALPHA + 5 * bound


def test_aci_update_closed_form_and_saturation() -> None:
    rng = np.random.default_rng(3)
    y = rng.standard_normal((50, 2))
    aci = AdaptiveConformal(alpha=0.2, gamma=0.1).fit(-np.ones_like(y), np.ones_like(y), y)
    assert aci.alpha_t == pytest.approx(0.2)
    # Per step: err = 1 - mean(covered) = 0.75.
    assert aci.update(np.array([True, False, False, False])) == pytest.approx(0.2 + 0.1 * -0.55)
    assert aci.update(True) == pytest.approx(0.145 + 0.1 * 0.2)
    assert aci.update(np.array([], dtype=bool)) == pytest.approx(0.165)  # no objects, no step
    assert aci.n_steps == 2 and aci.error_rate == pytest.approx(0.375)

    lower, upper = np.array([[0.0, 2.0]]), np.array([[1.0, 6.0]])
    state = aci.state_dict()
    low = AdaptiveConformal.from_state_dict({**state, "alpha_t": -0.01})
    lo, hi = low.interval(lower, upper)
    assert np.all(np.isinf(lo)) and np.all(np.isinf(hi))
    high = AdaptiveConformal.from_state_dict({**state, "alpha_t": 1.0})
    lo, hi = high.interval(lower, upper)
    np.testing.assert_array_equal(lo, [[0.5, 4.0]])
    np.testing.assert_array_equal(hi, [[0.5, 4.0]])


# --------------------------------------------------------------------------- #
# Too-small calibration sets
# --------------------------------------------------------------------------- #


def test_too_small_calibration_set_gives_infinite_bounds_and_warns() -> None:
    rng = np.random.default_rng(0)
    lower, upper, y = _heteroscedastic(rng, (5, 24), np.ones(24))
    for make in (CoordinateCQR, BoxwiseCQR, AdaptiveConformal):
        with pytest.warns(SmallCalibrationSetWarning, match="at least 9"):
            cal = make(alpha=0.1).fit(lower, upper, y)
        lo, hi = (
            cal.interval(lower, upper)
            if isinstance(cal, AdaptiveConformal)
            else cal.apply(lower, upper)
        )
        assert np.all(np.isneginf(lo)) and np.all(np.isposinf(hi))
    # Nine samples are enough for alpha = 0.1: finite, and no warning.
    lower, upper, y = _heteroscedastic(rng, (9, 24), np.ones(24))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        lo, hi = CoordinateCQR(0.1).fit(lower, upper, y).apply(lower, upper)
    assert np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))


def test_mondrian_sparse_and_empty_bins_are_infinite_never_pooled() -> None:
    rng = np.random.default_rng(4)
    lower, upper, y = _heteroscedastic(rng, (60, 3), np.ones(3))
    # 55 objects in bin 0, 5 in bin 1, none in bin 2.
    nmi = np.concatenate([np.full(55, 0.1), np.full(5, 0.5)])
    cal = MondrianCQR(0.1, bin_edges=(0.3, 0.7))
    with pytest.warns(SmallCalibrationSetWarning, match=r"bins \[1, 2\] hold \[5, 0\]"):
        cal.fit(lower, upper, y, nmi)
    assert cal.q_ is not None
    assert np.all(np.isfinite(cal.q_[0])) and np.all(np.isposinf(cal.q_[1:]))
    test_nmi = np.array([0.0, 0.5, 0.9])
    with pytest.warns(SmallCalibrationSetWarning, match=r"bins \[1, 2\]"):
        lo, hi = cal.apply(lower[:3], upper[:3], test_nmi)
    assert (
        np.all(np.isfinite(lo[0])) and np.all(np.isposinf(hi[1:])) and np.all(np.isneginf(lo[1:]))
    )
    # Objects only in the populated bin: finite, no warning.
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        lo, hi = cal.apply(lower[:3], upper[:3], np.array([0.0, 0.1, -3.0]))
    assert np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))


def test_nmi_bin_edges_equal_count() -> None:
    nmi = np.linspace(0.0, 1.0, 1001)
    edges = nmi_bin_edges(nmi, max_bins=4, min_count=100)
    np.testing.assert_allclose(edges, [0.25, 0.5, 0.75])
    assert nmi_bin_edges(nmi[:150], max_bins=4, min_count=100) == ()
    counts = np.bincount(MondrianCQR(bin_edges=edges).bin_index(nmi), minlength=4)
    assert counts.min() >= 100


# --------------------------------------------------------------------------- #
# State round trips
# --------------------------------------------------------------------------- #


def _fitted_calibrators(rng: np.random.Generator) -> tuple[list, np.ndarray, np.ndarray]:
    lower, upper, y = _heteroscedastic(rng, (120, 8, 3), np.ones(3))
    nmi = rng.uniform(size=120)
    aci = AdaptiveConformal(window=50).fit(lower[:100], upper[:100], y[:100])
    for t in range(100, 110):
        aci.observe(lower[t : t + 1], upper[t : t + 1], y[t : t + 1])
    calibrators = [
        CoordinateCQR().fit(lower, upper, y),
        BoxwiseCQR().fit(lower, upper, y),
        NormalizedCQR().fit(lower, upper, y),
        NormalizedCQR(mode="coordinate", scale_floor=0.2).fit(lower, upper, y),
        MondrianCQR(bin_edges=(0.5,)).fit(lower, upper, y, nmi),
        MondrianCQR(bin_edges=(0.5,), mode="boxwise").fit(lower, upper, y, nmi),
        aci,
    ]
    return calibrators, lower[110:], upper[110:]


def _outputs(cal: object, lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(cal, MondrianCQR):
        return cal.apply(lower, upper, np.linspace(0.0, 1.0, lower.shape[0]))
    if isinstance(cal, AdaptiveConformal):
        return cal.interval(lower, upper)
    assert isinstance(cal, CoordinateCQR | BoxwiseCQR | NormalizedCQR)
    return cal.apply(lower, upper)


def test_state_dict_round_trip_gives_identical_outputs() -> None:
    calibrators, lower, upper = _fitted_calibrators(np.random.default_rng(8))
    for cal in calibrators:
        state = cal.state_dict()
        assert isinstance(state["kind"], str)
        assert all(isinstance(v, np.ndarray | float | int | str) for v in state.values())
        direct = type(cal).from_state_dict(state)
        dispatched = load_calibrator(state)
        buffer = io.BytesIO()
        np.savez(buffer, **state)
        buffer.seek(0)
        with np.load(buffer) as npz:
            from_npz = load_calibrator(dict(npz))
        expected = _outputs(cal, lower, upper)
        for restored in (direct, dispatched, from_npz):
            assert type(restored) is type(cal)
            for got, want in zip(_outputs(restored, lower, upper), expected, strict=True):
                np.testing.assert_array_equal(got, want)


def test_state_dict_as_torch_tensors_loads_with_weights_only() -> None:
    # torch.load(weights_only=True) refuses numpy arrays; a checkpoint that
    # stores the arrays as tensors must still rebuild the same calibrator.
    torch = pytest.importorskip("torch")
    calibrators, lower, upper = _fitted_calibrators(np.random.default_rng(12))
    for cal in calibrators:
        state = {
            k: torch.from_numpy(v) if isinstance(v, np.ndarray) else v
            for k, v in cal.state_dict().items()
        }
        buffer = io.BytesIO()
        torch.save(state, buffer)
        buffer.seek(0)
        restored = load_calibrator(torch.load(buffer, weights_only=True))
        for got, want in zip(
            _outputs(restored, lower, upper), _outputs(cal, lower, upper), strict=True
        ):
            np.testing.assert_array_equal(got, want)


def test_aci_state_round_trip_continues_the_same_stream() -> None:
    rng = np.random.default_rng(9)
    lower, upper, y = _shift_stream(rng, 60)
    cal_y = 0.5 * rng.standard_normal((40, 3))
    a = AdaptiveConformal(gamma=0.05, window=30).fit(
        -np.ones_like(cal_y), np.ones_like(cal_y), cal_y
    )
    for t in range(30):
        a.observe(lower[t], upper[t], y[t])
    b = load_calibrator(a.state_dict())
    assert isinstance(b, AdaptiveConformal)
    for t in range(30, 60):
        np.testing.assert_array_equal(
            a.observe(lower[t], upper[t], y[t]), b.observe(lower[t], upper[t], y[t])
        )
        assert a.alpha_t == b.alpha_t
    assert a.error_rate == b.error_rate


# --------------------------------------------------------------------------- #
# Validation
# --------------------------------------------------------------------------- #


@pytest.mark.parametrize("alpha", [0.0, 1.0, -0.1, 1.5, float("nan"), True, "0.1"])
@pytest.mark.parametrize("make", [CoordinateCQR, BoxwiseCQR, MondrianCQR, AdaptiveConformal])
def test_alpha_outside_open_unit_interval_is_rejected(make: type, alpha: object) -> None:
    with pytest.raises(ValueError, match=r"alpha must be .*\(0, 1\)"):
        make(alpha=alpha)


@pytest.mark.parametrize("gamma", [0.0, -0.01, float("inf"), float("nan")])
def test_gamma_must_be_positive(gamma: float) -> None:
    with pytest.raises(ValueError, match="gamma must be finite and > 0"):
        AdaptiveConformal(gamma=gamma)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"bin_edges": (0.5, 0.5)}, "strictly increasing"),
        ({"bin_edges": (0.0, 0.5)}, r"open interval \(0, 1\)"),
        ({"bin_edges": (0.5, 1.2)}, r"open interval \(0, 1\)"),
        ({"mode": "joint"}, "mode must be 'coordinate' or 'boxwise'"),
        ({"scale_floor": 0.0}, "scale_floor must be finite and > 0"),
    ],
)
def test_mondrian_config_errors(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        MondrianCQR(**kwargs)


def test_window_must_be_non_negative_int() -> None:
    with pytest.raises(ValueError, match="window must be >= 0"):
        AdaptiveConformal(window=-1)
    with pytest.raises(ValueError, match="window must be an int"):
        AdaptiveConformal(window=2.5)  # type: ignore[arg-type]


def _fit(cal: object, lower: np.ndarray, upper: np.ndarray, y: np.ndarray) -> None:
    if isinstance(cal, MondrianCQR):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", SmallCalibrationSetWarning)  # one bin populated
            cal.fit(lower, upper, y, np.zeros(np.shape(lower)[0]))
    else:
        assert isinstance(cal, CoordinateCQR | BoxwiseCQR | NormalizedCQR | AdaptiveConformal)
        cal.fit(lower, upper, y)


CALIBRATORS = [CoordinateCQR, BoxwiseCQR, NormalizedCQR, MondrianCQR, AdaptiveConformal]


@pytest.mark.parametrize("make", CALIBRATORS)
def test_bad_calibration_inputs_are_rejected(make: type) -> None:
    good = np.zeros((20, 4))
    lo, hi = good - 1.0, good + 1.0
    with pytest.raises(ValueError, match="calibration set is empty"):
        _fit(make(), np.zeros((0, 4)), np.zeros((0, 4)), np.zeros((0, 4)))
    for bad_value in (np.nan, np.inf, -np.inf):
        for position in range(3):
            arrays = [lo.copy(), hi.copy(), good.copy()]
            arrays[position][3, 2] = bad_value
            name = ("lower", "upper", "y")[position]
            with pytest.raises(ValueError, match=rf"{name} contains 1 NaN or infinite .*\(3, 2\)"):
                _fit(make(), *arrays)
    with pytest.raises(ValueError, match=r"lower \(20, 4\) and upper \(20, 3\)"):
        _fit(make(), lo, hi[:, :3], good)
    with pytest.raises(ValueError, match=r"y \(19, 4\) and lower \(20, 4\)"):
        _fit(make(), lo, hi, good[:19])
    with pytest.raises(ValueError, match="lower exceeds upper at 1 entries"):
        crossed = lo.copy()
        crossed[0, 0] = 5.0
        _fit(make(), crossed, hi, good)
    with pytest.raises(ValueError, match=r"shape \(n, D\) or \(n, 8, 3\)"):
        _fit(make(), lo[:, 0], hi[:, 0], good[:, 0])


@pytest.mark.parametrize("make", CALIBRATORS)
def test_use_before_fit_raises_not_fitted(make: type) -> None:
    cal = make()
    lo, hi = -np.ones((2, 4)), np.ones((2, 4))
    with pytest.raises(NotFittedError, match="not fitted"):
        _outputs(cal, lo, hi)
    with pytest.raises(NotFittedError):
        cal.state_dict()
    if isinstance(cal, AdaptiveConformal):
        with pytest.raises(NotFittedError):
            cal.update(True)
        with pytest.raises(NotFittedError):
            cal.observe(lo, hi, np.zeros((2, 4)))


@pytest.mark.parametrize("make", CALIBRATORS)
def test_apply_with_other_coordinate_count_names_both(make: type) -> None:
    rng = np.random.default_rng(0)
    lower, upper, y = _heteroscedastic(rng, (30, 4), np.ones(4))
    cal = make()
    _fit(cal, lower, upper, y)
    with pytest.raises(ValueError, match=r"fitted on 4 coordinates.*shape \(2, 8, 3\)"):
        _outputs(cal, np.zeros((2, 8, 3)), np.ones((2, 8, 3)))


def test_nmi_and_update_inputs_are_checked() -> None:
    rng = np.random.default_rng(0)
    lower, upper, y = _heteroscedastic(rng, (30, 4), np.ones(4))
    with pytest.raises(ValueError, match=r"nmi must have one value per object, got nmi \(29,\)"):
        MondrianCQR().fit(lower, upper, y, np.zeros(29))
    nmi = np.zeros(30)
    nmi[4] = np.nan
    with pytest.raises(ValueError, match="nmi contains 1 NaN"):
        MondrianCQR().fit(lower, upper, y, nmi)
    aci = AdaptiveConformal().fit(lower, upper, y)
    with pytest.raises(ValueError, match="covered must be bools"):
        aci.update(np.array([0.5]))
    with pytest.raises(ValueError, match=r"scale must have one entry per coordinate"):
        BoxwiseCQR().fit(lower, upper, y, scale=np.ones(3))
    with pytest.raises(ValueError, match=r"scale must be > 0"):
        BoxwiseCQR().fit(lower, upper, y, scale=np.zeros(4))
    with pytest.raises(ValueError, match="only used in mode='boxwise'"):
        MondrianCQR().fit(lower, upper, y, np.zeros(30), scale=np.ones(4))


def test_state_dict_errors() -> None:
    with pytest.raises(ValueError, match="unknown calibrator kind 'nope'"):
        load_calibrator({"kind": "nope"})
    with pytest.raises(ValueError, match="no 'kind' entry"):
        load_calibrator({})
    rng = np.random.default_rng(0)
    lower, upper, y = _heteroscedastic(rng, (30, 4), np.ones(4))
    state = CoordinateCQR().fit(lower, upper, y).state_dict()
    with pytest.raises(ValueError, match="kind 'coordinate_cqr', expected 'boxwise_cqr'"):
        BoxwiseCQR.from_state_dict(state)
    with pytest.raises(ValueError, match="missing the entry 'q'"):
        CoordinateCQR.from_state_dict({k: v for k, v in state.items() if k != "q"})
    with pytest.raises(ValueError, match=r"alpha must be in the open interval"):
        CoordinateCQR.from_state_dict({**state, "alpha": 1.5})


def test_conformal_quantile_rejects_empty_scores() -> None:
    with pytest.raises(ValueError, match="at least one sample"):
        conformal_quantile(np.zeros((0, 3)), 0.1)


def test_the_package_re_exports_every_public_name_of_the_calibrators():
    import detector.conformal as package
    from detector.conformal import calibrators

    assert set(calibrators.__all__) <= set(package.__all__)
    assert all(getattr(package, name) is getattr(calibrators, name) for name in calibrators.__all__)
