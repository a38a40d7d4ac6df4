"""The certified clear range: calibration on a simulated detector, hand-built frames, state.

The coverage tests simulate a detector that misses cars with a probability
rising with range, and earlier in a worse sensor condition that one feature
measures (the other feature is noise). Each repetition fits the sequence on
one draw of calibration frames and counts, on fresh frames, how often no
un-held car of a corridor lies inside its clear range. The mean over the
repetitions is compared with ``1 - alpha`` within 3 standard errors of that
mean (computed from the repetitions), and from above with ``1 - alpha +
1/(n + 1)`` plus a stated slack for ties (frames whose nominal range is the
horizon and whose corridor is clear all have the ratio 1).
"""

from __future__ import annotations

import json
import math
import warnings
from fractions import Fraction
from typing import Any

import numpy as np
import pytest

from detector.conformal.clear_range import (
    DEFAULT_EDGES,
    ClearRangeCalibrator,
    ClearRangeConfig,
    ClearRangeNotFittedError,
    VisibleCars,
    accounted_share,
    car_risk_factors,
    check_edges,
    choose_score_threshold,
    clear_depth,
    clear_events,
    corridor_index,
    ego_corridor,
    kmeans_centres,
    lower_rank,
    match_cars,
    nearest_centre,
)

ALPHA = 0.1
TARGET = 0.55
"""Step 1's target on the simulated detector, which detects about 60% of the cars."""
CONFIG = ClearRangeConfig(alpha=ALPHA, target_detected_share=TARGET, objective="frames")
"""The per-frame objective; ``CARS`` is the object-level default."""
CARS = ClearRangeConfig(alpha=ALPHA, target_detected_share=TARGET)
TIE_SLACK = 0.005
"""Allowed excess of the event rate over 1 - alpha + 1/(n + 1), from ties at the horizon."""


def _simulate(
    rng: np.random.Generator, n_frames: int, cars_per_frame: float = 6.0
) -> tuple[VisibleCars, np.ndarray, np.ndarray]:
    """Frames of a detector whose misses depend on range and on the condition.

    ``cond`` ~ U(0, 1) (1 = worst); ``phi`` = (cond + noise, pure noise). A
    car at depth z is detected with probability ``sigmoid((z50 - z) / 5)``,
    ``z50 = 75 - 50 cond`` metres; its score is that probability plus noise;
    97% of the detected cars are contained by their bounds. Returns the cars,
    ``phi`` (n, 2) and ``cond`` (n,).
    """
    cond = rng.uniform(0.0, 1.0, n_frames)
    phi = np.column_stack(
        [cond + 0.05 * rng.standard_normal(n_frames), rng.standard_normal(n_frames)]
    )
    counts = rng.poisson(cars_per_frame, n_frames)
    frame = np.repeat(np.arange(n_frames), counts)
    m = len(frame)
    x = rng.uniform(-11.0, 11.0, m)
    z = rng.uniform(3.0, 75.0, m)
    p_detect = 1.0 / (1.0 + np.exp((z - (75.0 - 50.0 * cond[frame])) / 5.0))
    detected = rng.uniform(size=m) < p_detect
    score = np.clip(p_detect + 0.15 * rng.standard_normal(m), 0.01, 1.0)
    contained = detected & (rng.uniform(size=m) < 0.97)
    cars = VisibleCars(
        frame=frame,
        x=x,
        z=z,
        match_score=np.where(detected, score, -np.inf),
        contained=contained,
        n_frames=n_frames,
    )
    return cars, phi, cond


def _three_se(per_rep: np.ndarray) -> np.ndarray:
    return 3.0 * per_rep.std(axis=0, ddof=1) / math.sqrt(per_rep.shape[0])


# --------------------------------------------------------------------------- #
# Calibration on the simulated detector
# --------------------------------------------------------------------------- #


def test_event_rate_meets_the_level_per_corridor_and_is_not_loose() -> None:
    rng = np.random.default_rng(20250101)
    config = CONFIG
    reps, n_cal, n_test = 60, 1000, 2000
    rates, medians, frame_shares = [], [], []
    for _ in range(reps):
        cars, phi, _ = _simulate(rng, n_cal)
        calibrator = ClearRangeCalibrator(config).fit(cars, phi, rng)
        test, test_phi, _ = _simulate(rng, n_test)
        ranges = calibrator.predict(test_phi)
        assert ranges.shape == (n_test, 5)
        assert np.all(ranges <= config.horizon_m)
        held = test.held(calibrator.score_threshold_)
        rates.append(clear_events(test, held, ranges, calibrator.edges).mean(axis=0))
        medians.append(np.median(ranges, axis=0))
        detected = np.bincount(
            test.frame,
            weights=test.detected(calibrator.score_threshold_).astype(float),
            minlength=n_test,
        )
        visible = np.bincount(test.frame, minlength=n_test)
        frame_shares.append(np.mean(np.where(visible > 0, detected / np.maximum(visible, 1), 1.0)))
    rate = np.mean(rates, axis=0)
    tol = _three_se(np.asarray(rates))
    n_conformal = calibrator.part_sizes_[2]
    assert n_conformal == 400
    assert np.all(rate >= 1.0 - ALPHA - tol), (rate, tol)
    assert np.all(rate <= 1.0 - ALPHA + 1.0 / (n_conformal + 1) + TIE_SLACK + tol), (rate, tol)
    # Not the trivial range 0: a useful distance in every corridor.
    assert np.all(np.mean(medians, axis=0) > 30.0)
    # Step 1 kept the expected per-frame detected share at the target, and used the threshold.
    assert np.mean(frame_shares) >= TARGET - _three_se(np.asarray(frame_shares)[:, None])[0]
    assert calibrator.score_threshold_ > 0.05


def test_worse_condition_gives_a_shorter_range() -> None:
    cars, phi, _ = _simulate(np.random.default_rng(5), 3000)
    calibrator = ClearRangeCalibrator(CONFIG)
    calibrator.fit(cars, phi, np.random.default_rng(6))
    good = calibrator.predict(np.array([0.1, 0.0]))
    bad = calibrator.predict(np.array([0.9, 0.0]))
    assert good.shape == bad.shape == (5,)
    assert np.all(good > 1.5 * bad), (good, bad)
    # Monotone along the condition, per corridor.
    sweep = calibrator.predict(np.column_stack([np.linspace(0, 1, 11), np.zeros(11)]))
    assert np.all(np.diff(sweep, axis=0) <= 1e-9)


def test_mondrian_bins_hold_the_level_in_the_short_range_bin() -> None:
    rng = np.random.default_rng(7)
    config = ClearRangeConfig(
        alpha=ALPHA, target_detected_share=TARGET, mondrian_bins=2, objective="frames"
    )
    rates = []
    for _ in range(20):
        cars, phi, _ = _simulate(rng, 1500)
        calibrator = ClearRangeCalibrator(config).fit(cars, phi, rng)
        test, test_phi, _ = _simulate(rng, 2000)
        events = clear_events(
            test, test.held(calibrator.score_threshold_), calibrator.predict(test_phi)
        )
        short = calibrator.mondrian_bin(test_phi) == 0  # the worse-condition half
        rates.append((events & short).sum(axis=0) / short.sum(axis=0))
    rate = np.mean(rates, axis=0)
    assert np.all(rate >= 1.0 - ALPHA - _three_se(np.asarray(rates))), rate
    assert calibrator.t_ is not None and calibrator.t_.shape == (5, 2)


def test_a_fixed_threshold_skips_step_one() -> None:
    cars, phi, _ = _simulate(np.random.default_rng(8), 500)
    calibrator = ClearRangeCalibrator().fit(
        cars, phi, np.random.default_rng(9), score_threshold=0.4
    )
    assert calibrator.score_threshold_ == 0.4
    assert calibrator.part_sizes_[0] == 0
    assert sum(calibrator.part_sizes_) == 500
    no_step = ClearRangeCalibrator(ClearRangeConfig(target_detected_share=None))
    no_step.fit(cars, phi, np.random.default_rng(9))
    assert no_step.score_threshold_ == -np.inf
    assert no_step.part_sizes_ == calibrator.part_sizes_


def test_too_few_conformal_frames_give_range_zero_and_warn() -> None:
    cars, phi, _ = _simulate(np.random.default_rng(10), 20)
    no_step1 = ClearRangeConfig(target_detected_share=None, objective="frames", mondrian_bins=1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        calibrator = ClearRangeCalibrator(no_step1).fit(cars, phi, np.random.default_rng(11))
    # 20 frames: 30% / (1 - 30%) of them for the model, 11 conformal: floor(0.1 * 12) = 1.
    assert calibrator.part_sizes_ == (0, 9, 11)
    assert calibrator.t_ is not None and np.all(calibrator.t_ > 0)
    tiny = ClearRangeCalibrator(
        ClearRangeConfig(
            target_detected_share=None, model_share=0.6, objective="frames", mondrian_bins=1
        )
    )
    with pytest.warns(UserWarning, match="clear range is 0"):
        tiny.fit(cars, phi, np.random.default_rng(11))
    assert tiny.part_sizes_ == (0, 17, 3)
    assert np.all(tiny.predict(phi) == 0.0)


def test_lower_rank_matches_exact_arithmetic() -> None:
    for n in range(1, 300):
        for percent in (1, 5, 10, 20, 30, 70):
            exact = math.floor(Fraction(percent, 100) * (n + 1))
            assert int(lower_rank(n, percent / 100)) == exact, (n, percent)


# --------------------------------------------------------------------------- #
# The score threshold
# --------------------------------------------------------------------------- #


def test_choose_score_threshold_known_values() -> None:
    # Frame 0: cars matched at 0.9 and 0.5; frame 1: one at 0.7, one missed; frame 2 empty.
    scores = np.array([0.9, 0.5, 0.7, -np.inf])
    frame = np.array([0, 0, 1, 1])
    # Per-frame missed shares at lambda = 0.5 / 0.7 / 0.9: (0, .5, 0) / (.5, .5, 0) / (.5, 1, 0).
    # Their means 1/6, 1/3, 1/2 against 1 - 0.6.
    empirical = choose_score_threshold(scores, frame, 3, 0.6, rule="empirical")
    assert empirical.threshold == 0.7
    assert empirical.risk_bound == pytest.approx(1.0 / 3.0)
    assert empirical.frame_detected_share == pytest.approx(2.0 / 3.0)
    assert empirical.detected_share == pytest.approx(0.5)
    assert empirical.feasible
    # CRC: (sum L + 1) / (n + 1) = 1.5 / 4, 2 / 4, 2.5 / 4 against 0.5.
    crc = choose_score_threshold(scores, frame, 3, 0.5, rule="crc")
    assert crc.threshold == 0.7
    assert crc.risk_bound == pytest.approx(0.5)
    strict = choose_score_threshold(scores, frame, 3, 0.6, rule="crc")
    assert strict.threshold == 0.5
    assert strict.detected_share == pytest.approx(0.75)


def test_unreachable_target_keeps_every_detection_and_warns() -> None:
    scores = np.array([0.9, -np.inf, -np.inf])
    with pytest.warns(UserWarning, match="misses too many cars"):
        out = choose_score_threshold(scores, np.array([0, 0, 0]), 1, 0.9, rule="empirical")
    assert out.threshold == 0.9
    assert not out.feasible
    with pytest.warns(UserWarning, match="no visible car is matched"):
        none = choose_score_threshold(np.array([-np.inf]), np.array([0]), 1, 0.5)
    assert none.threshold == -np.inf and not none.feasible
    # No visible car at all: nothing to miss.
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        empty = choose_score_threshold(np.zeros(0), np.zeros(0, dtype=int), 30, 0.9)
    assert empty.feasible and empty.threshold == -np.inf


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"target_detected_share": 1.0}, "target_detected_share"),
        ({"rule": "median"}, "rule"),
        ({"n_frames": 0}, "n_frames"),
    ],
)
def test_choose_score_threshold_validation(kwargs: dict, match: str) -> None:
    args: dict[str, Any] = {"n_frames": 1, "target_detected_share": 0.5, "rule": "crc"} | kwargs
    with pytest.raises(ValueError, match=match):
        choose_score_threshold(np.array([0.5]), np.array([0]), **args)


# --------------------------------------------------------------------------- #
# Hand-built frames
# --------------------------------------------------------------------------- #


def test_corridor_index_known_values() -> None:
    x = np.array([-10.0, -9.99, -6.0, -2.0001, 0.0, 2.0, 9.999, 10.0, -10.5, np.nan])
    assert corridor_index(x).tolist() == [0, 0, 1, 1, 2, 3, 4, -1, -1, -1]
    assert corridor_index(np.array([-7.0, 0.0, 7.0]), (-8.0, 0.0, 8.0)).tolist() == [0, 1, 1]
    assert ego_corridor() == 2
    assert ego_corridor((-6.0, -3.0, 0.0, 3.0, 6.0)) == 2


@pytest.mark.parametrize(
    "edges", [(-5.0, 0.0, 6.0), (-6.0, 0.0, 5.0), (-10.0, 2.0, 2.0, 10.0), (0.0,), (-np.inf, 10.0)]
)
def test_edges_must_be_increasing_and_cover_the_neighbour_lanes(edges: tuple) -> None:
    with pytest.raises(ValueError, match="edges"):
        check_edges(edges)


def test_clear_depth_and_events_hand_built() -> None:
    cars = VisibleCars(
        frame=np.array([0, 0, 0, 0, 1]),
        x=np.array([0.0, 0.5, -8.0, 12.0, 3.0]),
        z=np.array([30.0, 20.0, 5.0, 4.0, 95.0]),
        match_score=np.array([-np.inf, 0.8, 0.9, -np.inf, -np.inf]),
        contained=np.array([False, True, True, False, False]),
        n_frames=2,
    )
    held = cars.held(0.5)
    assert held.tolist() == [False, True, True, False, False]
    depth = clear_depth(cars, held, DEFAULT_EDGES, horizon_m=80.0)
    expected = np.full((2, 5), 80.0)
    expected[0, 2] = 30.0  # the held car at 20 m is accounted for by its box
    assert np.array_equal(depth, expected)
    # At a higher threshold the car at 20 m is no longer reported.
    assert clear_depth(cars, cars.held(0.85))[0, 2] == 20.0
    ranges = np.full((2, 5), 40.0)
    events = clear_events(cars, held, ranges)
    assert events[0].tolist() == [True, True, False, True, True]
    assert events[1].all()  # 95 m lies beyond any range


def _box(x: float, z: float) -> np.ndarray:
    """(8, 3) corners of an axis-aligned car centred at (x, z) on the road."""
    dx, dz = 0.8, 2.0
    xs = np.array([dx, dx, -dx, -dx, dx, dx, -dx, -dx]) + x
    ys = np.array([0, 0, 0, 0, -1.5, -1.5, -1.5, -1.5], dtype=float) + 1.65
    zs = np.array([dz, -dz, -dz, dz, dz, -dz, -dz, dz]) + z
    return np.stack([xs, ys, zs], axis=1)


def test_match_cars_is_greedy_by_score_on_centre_distance() -> None:
    cars = np.stack([_box(0.0, 10.0), _box(3.0, 10.0), _box(-5.0, 30.0)])
    det = np.stack([_box(0.5, 10.0), _box(2.0, 10.0), _box(20.0, 20.0)])
    score = np.array([0.9, 0.8, 0.95])
    lower = det - 1.0
    upper = det + 1.0
    upper[1] = det[1] + 0.1  # the second detection is too narrow for its car
    lower[1] = det[1] - 0.1
    out = match_cars(det, lower, upper, score, cars)
    # Detection 0 takes car 0 (0.5 m); detection 1 finds car 0 taken and takes car 1 (1 m).
    assert out.detection.tolist() == [0, 1, -1]
    assert out.score.tolist() == [0.9, 0.8, -np.inf]
    assert out.contained.tolist() == [True, False, False]
    # The order of the scores decides who takes a car both want.
    pair = np.stack([_box(0.0, 10.0), _box(1.5, 10.0)])
    dets = np.stack([_box(0.6, 10.0), _box(0.2, 10.0)])  # P: 0.6 / 0.9 m, Q: 0.2 / 1.3 m
    wide_lo, wide_hi = dets - 5.0, dets + 5.0
    first_p = match_cars(dets, wide_lo, wide_hi, np.array([0.9, 0.8]), pair)
    assert first_p.detection.tolist() == [0, 1]
    first_q = match_cars(dets, wide_lo, wide_hi, np.array([0.8, 0.9]), pair)
    assert first_q.detection.tolist() == [1, 0]
    assert first_q.contained.all()
    near = match_cars(dets, wide_lo, wide_hi, np.array([0.9, 0.8]), pair, 1.0)
    assert near.detection.tolist() == [0, -1]
    empty = match_cars(
        np.zeros((0, 8, 3)), np.zeros((0, 8, 3)), np.zeros((0, 8, 3)), np.zeros(0), cars
    )
    assert empty.detection.tolist() == [-1, -1, -1] and not empty.contained.any()


def test_accounted_share_hand_built() -> None:
    ranges = np.array([[10.0, 20.0, 30.0, 40.0, 50.0], [0.0, 0.0, 5.0, 0.0, 0.0]])
    frame = np.array([0, 0, 0, 0, 0, 1, 1])
    x = np.array([0.0, 0.0, -8.0, 12.0, 5.9, 2.0, -2.0])
    z = np.array([35.0, 25.0, 5.0, 100.0, 40.0, 1.0, 4.0])
    held = np.array([False, False, True, False, False, False, False])
    detected = np.array([False, True, True, False, False, False, False])
    out = accounted_share(frame, x, z, held, ranges, detected=detected)
    # Beyond its range (35 >= 30), inside it, held, outside every corridor (never beyond),
    # exactly at its range, beyond range 0, inside range 5.
    assert out.accounted.tolist() == [True, False, True, False, True, True, False]
    assert out.beyond.tolist() == [True, False, False, False, True, True, False]
    s = out.summary
    assert (s.n_cars, s.n_frames, s.ego_corridor) == (7, 2, 2)
    assert s.accounted_share == pytest.approx(4 / 7)
    assert s.held_share == pytest.approx(1 / 7)
    assert s.beyond_share == pytest.approx(3 / 7)
    assert s.detected_share == pytest.approx(2 / 7)
    assert s.median_ego_range_m == pytest.approx(17.5)
    assert json.loads(json.dumps(s.to_dict()))["accounted_share"] == pytest.approx(4 / 7)
    # A car outside every corridor counts when held.
    outside = accounted_share(
        np.array([0]), np.array([12.0]), np.array([1.0]), np.array([True]), ranges
    )
    assert outside.accounted.tolist() == [True]
    assert math.isnan(outside.summary.detected_share)


def test_visible_cars_from_frames_and_select() -> None:
    cars = VisibleCars.from_frames(
        x=[np.array([0.0, 1.0]), np.zeros(0), np.array([2.0])],
        z=[np.array([10.0, 20.0]), np.zeros(0), np.array([30.0])],
        match_score=[np.array([0.5, -np.inf]), np.zeros(0), np.array([0.7])],
        contained=[np.array([True, True]), np.zeros(0, bool), np.array([False])],
    )
    assert cars.frame.tolist() == [0, 0, 2]
    assert cars.n_frames == 3
    # An unmatched car is never contained.
    assert cars.contained.tolist() == [True, False, False]
    sub = cars.select_frames(np.array([2, 0]))
    assert sub.frame.tolist() == [1, 1, 0]
    assert sub.z.tolist() == [10.0, 20.0, 30.0]
    with pytest.raises(ValueError, match="VisibleCars.frame"):
        VisibleCars(np.array([3]), np.zeros(1), np.ones(1), np.array([0.5]), np.array([True]), 2)
    with pytest.raises(ValueError, match="VisibleCars.match_score"):
        VisibleCars(np.array([0]), np.zeros(1), np.ones(1), np.array([np.nan]), np.array([True]), 1)


# --------------------------------------------------------------------------- #
# State and validation
# --------------------------------------------------------------------------- #


@pytest.mark.parametrize(("bins", "objective"), [(1, "cars"), (1, "frames"), (3, "frames")])
@pytest.mark.parametrize("target", [TARGET, None])
def test_to_dict_round_trip_through_json(bins: int, objective: str, target: float | None) -> None:
    cars, phi, _ = _simulate(np.random.default_rng(12), 600)
    config = ClearRangeConfig(
        target_detected_share=target,
        mondrian_bins=bins,
        objective="cars" if objective == "cars" else "frames",
    )
    calibrator = ClearRangeCalibrator(config).fit(
        cars, phi, np.random.default_rng(13), feature_names=("cond", "noise")
    )
    state = json.loads(json.dumps(calibrator.to_dict(), allow_nan=False))
    restored = ClearRangeCalibrator.from_dict(state)
    assert restored.config == config
    assert restored.edges == DEFAULT_EDGES
    assert restored.score_threshold_ == calibrator.score_threshold_
    assert restored.part_sizes_ == calibrator.part_sizes_
    assert restored.feature_names_ == ("cond", "noise")
    probe = np.random.default_rng(14).normal(0.5, 0.5, (50, 2))
    assert np.array_equal(restored.predict(probe), calibrator.predict(probe))
    assert np.array_equal(restored.mondrian_bin(probe), calibrator.mondrian_bin(probe))
    with pytest.raises(ValueError, match="kind"):
        ClearRangeCalibrator.from_dict({**state, "kind": "coordinate_cqr"})
    with pytest.raises(ValueError, match="missing"):
        ClearRangeCalibrator.from_dict({k: v for k, v in state.items() if k != "t"})


def test_fit_is_deterministic_given_the_generator() -> None:
    cars, phi, _ = _simulate(np.random.default_rng(15), 400)
    a = ClearRangeCalibrator(CONFIG).fit(cars, phi, np.random.default_rng(16)).to_dict()
    b = ClearRangeCalibrator(CONFIG).fit(cars, phi, np.random.default_rng(16)).to_dict()
    assert a == b


def test_not_fitted_and_shape_errors() -> None:
    calibrator = ClearRangeCalibrator(CONFIG)
    with pytest.raises(ClearRangeNotFittedError):
        calibrator.predict(np.zeros(2))
    with pytest.raises(ClearRangeNotFittedError):
        calibrator.to_dict()
    cars, phi, _ = _simulate(np.random.default_rng(17), 300)
    with pytest.raises(ValueError, match="one row per frame"):
        calibrator.fit(cars, phi[:-1], np.random.default_rng(0))
    with pytest.raises(ValueError, match="Generator"):
        calibrator.fit(cars, phi, 0)  # type: ignore[arg-type]
    calibrator.fit(cars, phi, np.random.default_rng(0))
    with pytest.raises(ValueError, match="2 features"):
        calibrator.predict(np.zeros(3))
    with pytest.raises(ValueError, match="finite"):
        calibrator.predict(np.array([np.nan, 0.0]))


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"alpha": 0.0}, "alpha"),
        ({"alpha": 1.0}, "alpha"),
        ({"edges": (-4.0, 0.0, 4.0)}, "edges"),
        ({"horizon_m": 0.0}, "horizon_m"),
        ({"horizon_m": np.inf}, "horizon_m"),
        ({"target_detected_share": 1.0}, "target_detected_share"),
        ({"threshold_rule": "max"}, "threshold_rule"),
        ({"threshold_share": 0.0}, "threshold_share"),
        ({"model_share": 1.0}, "model_share"),
        ({"threshold_share": 0.5, "model_share": 0.5}, "model_share"),
        ({"min_nominal_m": 0.0}, "min_nominal_m"),
        ({"min_nominal_m": 100.0}, "min_nominal_m"),
        ({"ridge": -1.0}, "ridge"),
        ({"iterations": 0}, "iterations"),
        ({"mondrian_bins": 0}, "mondrian_bins"),
        ({"mondrian_bins": 2.0}, "mondrian_bins"),
        ({"mondrian_by": "weather"}, "mondrian_by"),
    ],
)
def test_config_errors_name_the_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ValueError, match=f"ClearRangeConfig.{field}"):
        ClearRangeConfig(**kwargs)


def test_the_car_objective_leaves_at_most_alpha_of_the_cars_unaccounted() -> None:
    """Object level: the share of visible cars un-held inside their corridor's range."""
    rng = np.random.default_rng(20261224)
    reps, n_cal, n_test = 40, 1000, 2000
    shares, medians = [], []
    for _ in range(reps):
        cars, phi, _ = _simulate(rng, n_cal)
        calibrator = ClearRangeCalibrator(CARS).fit(cars, phi, rng)
        test, test_phi, _ = _simulate(rng, n_test)
        ranges = calibrator.predict(test_phi)
        held = test.held(calibrator.score_threshold_)
        corridor = corridor_index(test.x, calibrator.edges)
        inside = corridor >= 0
        within = test.z < ranges[test.frame, np.maximum(corridor, 0)]
        unaccounted = inside & ~held & within
        shares.append(unaccounted.sum() / inside.sum())
        medians.append(np.median(ranges))
    share = float(np.mean(shares))
    tol = 3.0 * float(np.std(shares, ddof=1)) / math.sqrt(reps)
    assert share <= ALPHA + tol, (share, tol)
    # Conformal risk control is tight: the bound is nearly used up, and the range is useful.
    assert share >= ALPHA - 0.03, share
    assert float(np.mean(medians)) > 20.0


def test_the_car_objective_adapts_and_certifies_less_than_the_frames_one_leaves() -> None:
    cars, phi, _ = _simulate(np.random.default_rng(5), 3000)
    by_cars = ClearRangeCalibrator(CARS).fit(cars, phi, np.random.default_rng(6))
    good, bad = by_cars.predict(np.array([0.1, 0.0])), by_cars.predict(np.array([0.9, 0.0]))
    assert np.all(good > 1.5 * bad), (good, bad)
    # Cars missed beyond the conformal part's budget: no car is ever certified out.
    nobody = ClearRangeConfig(alpha=0.001, target_detected_share=TARGET)
    assert np.all(ClearRangeCalibrator(nobody).fit(cars, phi, np.random.default_rng(6)).t_ == 0)


def test_car_risk_factors_against_a_hand_count() -> None:
    # One corridor (edges -6, 6), 4 frames of one car each at z = 10, 20, 30, 40; none held;
    # nominal 10 m everywhere: ratios 1, 2, 3, 4. B = 1, N = 1, n = 4: budget
    # alpha * 1 * 5 - 1; alpha = 0.6 -> 2 cars may be inside -> t = the third ratio, 3.
    cars = VisibleCars(
        frame=np.arange(4),
        x=np.zeros(4),
        z=np.array([10.0, 20.0, 30.0, 40.0]),
        match_score=np.full(4, -np.inf),
        contained=np.zeros(4, dtype=bool),
        n_frames=4,
    )
    nominal = np.full((4, 1), 10.0)
    held = np.zeros(4, dtype=bool)
    edges = (-6.0, 6.0)
    assert car_risk_factors(cars, held, nominal, 0.6, edges)[0] == 3.0
    assert car_risk_factors(cars, held, nominal, 0.1, edges)[0] == 0.0  # budget < 0
    assert car_risk_factors(cars, np.ones(4, dtype=bool), nominal, 0.6, edges)[0] == 80.0


def test_mondrian_bins_of_the_car_objective_hold_it_in_the_worse_condition_bin() -> None:
    rng = np.random.default_rng(11)
    config = ClearRangeConfig(alpha=ALPHA, target_detected_share=TARGET, mondrian_bins=2)
    shares = []
    for _ in range(15):
        cars, phi, _ = _simulate(rng, 1500)
        calibrator = ClearRangeCalibrator(config).fit(cars, phi, rng)
        test, test_phi, _ = _simulate(rng, 2000)
        ranges = calibrator.predict(test_phi)
        corridor = corridor_index(test.x, calibrator.edges)
        inside = corridor >= 0
        c = np.maximum(corridor, 0)
        short = calibrator.mondrian_bin(test_phi)[test.frame, c] == 0  # the worse half
        out = inside & short & ~test.held(calibrator.score_threshold_)
        out &= test.z < ranges[test.frame, c]
        shares.append(out.sum() / (inside & short).sum())
    tol = 3.0 * float(np.std(shares, ddof=1)) / math.sqrt(len(shares))
    assert float(np.mean(shares)) <= ALPHA + tol, shares
    assert calibrator.t_ is not None and calibrator.t_.shape == (5, 2)


# --------------------------------------------------------------------------- #
# Mondrian groups of the condition features
# --------------------------------------------------------------------------- #


def _simulate_fog(
    rng: np.random.Generator, n_frames: int, fog_share: float = 0.3
) -> tuple[VisibleCars, np.ndarray, np.ndarray]:
    """Two conditions: clear frames find cars to about 70 m, fog frames to about 25 m.

    The condition shows in the features but not linearly: ``phi[0]`` is near 0
    in clear frames and near -1.5 or +1.5 (at random) in fog, so a linear range
    model cannot tell fog from its mean; ``phi[1]`` is noise. Returns the cars,
    ``phi`` (n, 2) and the fog flag (n,).
    """
    fog = rng.uniform(size=n_frames) < fog_share
    sign = np.where(rng.uniform(size=n_frames) < 0.5, -1.0, 1.0)
    phi = np.column_stack(
        [1.5 * fog * sign + 0.1 * rng.standard_normal(n_frames), rng.standard_normal(n_frames)]
    )
    counts = rng.poisson(6.0, n_frames)
    frame = np.repeat(np.arange(n_frames), counts)
    m = len(frame)
    z = rng.uniform(3.0, 75.0, m)
    reach = np.where(fog[frame], 25.0, 70.0)
    p_detect = 1.0 / (1.0 + np.exp((z - reach) / 4.0))
    detected = rng.uniform(size=m) < p_detect
    score = np.clip(p_detect + 0.15 * rng.standard_normal(m), 0.01, 1.0)
    cars = VisibleCars(
        frame=frame,
        x=rng.uniform(-11.0, 11.0, m),
        z=z,
        match_score=np.where(detected, score, -np.inf),
        contained=detected & (rng.uniform(size=m) < 0.97),
        n_frames=n_frames,
    )
    return cars, phi, fog


def _unaccounted_share_in(
    calibrator: ClearRangeCalibrator, test: VisibleCars, test_phi: np.ndarray, frames: np.ndarray
) -> float:
    ranges = calibrator.predict(test_phi)
    corridor = corridor_index(test.x, calibrator.edges)
    c = np.maximum(corridor, 0)
    inside = (corridor >= 0) & frames[test.frame]
    out = inside & ~test.held(calibrator.score_threshold_) & (test.z < ranges[test.frame, c])
    return float(out.sum() / inside.sum())


def test_kmeans_centres_are_the_means_of_separated_blobs() -> None:
    rng = np.random.default_rng(3)
    a = rng.normal(0.0, 0.3, (40, 2))
    b = rng.normal(10.0, 0.3, (60, 2))
    centres = kmeans_centres(np.concatenate([a, b]), 2, np.random.default_rng(4))
    centres = centres[np.argsort(centres[:, 0])]
    assert np.allclose(centres, [a.mean(axis=0), b.mean(axis=0)], atol=1e-12)
    assert nearest_centre(np.array([[0.1, 0.0], [9.0, 11.0]]), centres).tolist() == [0, 1]


def test_condition_groups_hold_the_car_objective_in_the_worse_condition() -> None:
    """Over the mix the guarantee is marginal; grouped by condition it holds in fog too."""
    rng = np.random.default_rng(24)
    grouped = ClearRangeConfig(
        alpha=ALPHA, target_detected_share=TARGET, mondrian_bins=4, mondrian_by="condition"
    )
    marginal = ClearRangeConfig(alpha=ALPHA, target_detected_share=TARGET, mondrian_bins=1)
    fog_grouped, fog_marginal, clear_grouped = [], [], []
    for _ in range(12):
        cars, phi, _ = _simulate_fog(rng, 1500)
        test, test_phi, fog = _simulate_fog(rng, 2000)
        seed = int(rng.integers(2**31))
        by_group = ClearRangeCalibrator(grouped).fit(cars, phi, np.random.default_rng(seed))
        pooled = ClearRangeCalibrator(marginal).fit(cars, phi, np.random.default_rng(seed))
        fog_grouped.append(_unaccounted_share_in(by_group, test, test_phi, fog))
        clear_grouped.append(_unaccounted_share_in(by_group, test, test_phi, ~fog))
        fog_marginal.append(_unaccounted_share_in(pooled, test, test_phi, fog))
    tol = 3.0 * float(np.std(fog_grouped, ddof=1)) / math.sqrt(len(fog_grouped))
    assert float(np.mean(fog_grouped)) <= ALPHA + tol, fog_grouped
    assert float(np.mean(clear_grouped)) <= ALPHA + tol, clear_grouped
    # The set-up needs the groups: pooled, the fog frames miss the level.
    assert float(np.mean(fog_marginal)) > ALPHA + tol, fog_marginal
    centres = by_group.group_centres_
    assert centres is not None and centres.shape == (4, 2)


def test_condition_groups_round_trip_and_old_states_read_as_range_bins() -> None:
    cars, phi, _ = _simulate_fog(np.random.default_rng(7), 800)
    config = ClearRangeConfig(mondrian_bins=3, mondrian_by="condition")
    calibrator = ClearRangeCalibrator(config).fit(cars, phi, np.random.default_rng(8))
    state = json.loads(json.dumps(calibrator.to_dict(), allow_nan=False))
    restored = ClearRangeCalibrator.from_dict(state)
    assert restored.config == config
    probe = np.random.default_rng(9).normal(0.5, 0.5, (40, 2))
    assert np.array_equal(restored.predict(probe), calibrator.predict(probe))
    assert np.array_equal(restored.mondrian_bin(probe), calibrator.mondrian_bin(probe))
    ranged = ClearRangeCalibrator(ClearRangeConfig(mondrian_bins=3)).fit(
        cars, phi, np.random.default_rng(8)
    )
    old = ranged.to_dict()
    del old["group_centres"], old["config"]["mondrian_by"]
    again = ClearRangeCalibrator.from_dict(old)
    assert again.config.mondrian_by == "range"
    assert np.array_equal(again.predict(probe), ranged.predict(probe))
