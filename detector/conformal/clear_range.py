"""The certified clear range: how far ahead, per lane, no visible car went unreported.

The bounds of the conformal calibrators cover the cars the detector
reports; a planner also needs a statement about the cars it does not report.
This module gives one per lateral corridor (docs/design.md §4, "Misses"): a
forward distance ``R_c`` up to which, at level ``1 - alpha``, no visible car
is left unaccounted for, adaptive to the sensors' condition. The object-level
evaluation that combines it with the bounds is :func:`accounted_share`
(docs/design.md §5, "Object-level accounted share").

Frames and units
----------------
Rectified camera frame (x right, y down, z forward), metres. A corridor is a
fixed band ``[e_j, e_{j+1})`` of camera ``x``; the default edges
``(-10, -6, -2, 2, 6, 10)`` are five 4 m lanes centred on the camera, the ego
lane being corridor 2. A car is placed by one point ``(x, z)`` of it, the
same point in calibration and use: the bottom-face centre of its box by
default (the location of a KITTI label); pass its nearest corner instead for
a statement about bumpers rather than centres.

Held cars
---------
A visible car is *held* when the honest matching rule (greedy by descending
score, each detection to the nearest unmatched car with bird's-eye centre
distance < 2 m; it never looks at how well the box fits) gives it a reported
detection whose calibrated bounds contain all 8 of its corners. A held car is
accounted for by its box; every other visible car must lie beyond the clear
range of its corridor. :func:`match_cars` computes the match and the
containment; a detection is *reported* when its score reaches the score
threshold ``lambda`` of the sequence below.

Greedy matching by descending score makes the match of a detection depend
only on the detections scored above it, so dropping every detection below
``lambda`` leaves the other matches unchanged: the score of a car's matched
detection at ``lambda = -inf`` (``VisibleCars.match_score``) says for every
``lambda`` at once whether the car is detected (``match_score >= lambda``)
and held (that, and ``contained``).

The clear range
---------------
For frame ``i`` and corridor ``c`` let ``d*_{i,c}`` be the forward depth
``z`` of the nearest visible car in the corridor that is not held (``+inf``
when there is none) and ``D_{i,c} = min(d*_{i,c}, H)`` with the horizon
``H`` (default 80 m). With ``phi`` the frame's sensor-condition features
(:mod:`detector.condition`) and a nominal range model ``f_c(phi) > 0``::

    R_c(phi) = min(H, t_c f_c(phi))

``f_c`` is a linear quantile regression of ``log D`` at level ``alpha`` on
``[1, phi]`` (standardised, a small ridge on the slopes, solved by
iteratively reweighted least squares: deterministic), fitted on one part of
the calibration frames and clipped into ``[min_nominal_m, H]``. ``t_c`` is
the split-conformal lower quantile of the ratios ``r_i = D_{i,c} / f_c(phi_i)``
on another part, of ``n`` frames: the ``k``-th smallest with
``k = floor(alpha (n + 1))``, and ``t_c = 0`` when ``k = 0`` (too few frames:
the range is 0, which is always true).

Guarantee. For a new frame exchangeable with the ``n`` frames of the
conformal part (given the threshold and the range model, which were fitted
on other frames), per corridor ``c``::

    P(no un-held visible car in corridor c has z < R_c(phi)) >= 1 - alpha.

Proof sketch: ``f_c`` and ``lambda`` are fixed given the other parts, so the
``n + 1`` ratios ``r_1 .. r_n, r_new`` are exchangeable. ``r_new < r_(k)``
means that at most ``k`` of the ``n + 1`` ratios are ``<= r_new`` (itself
included); at most ``k`` indices can have that property, so by exchangeability
it has probability ``<= k / (n + 1) <= alpha``. Otherwise
``r_new >= t_c``, i.e. ``D_new >= t_c f_c(phi_new) >= R_c``, and since
``R_c <= H`` this means ``d*_new >= R_c``: no un-held car closer than
``R_c``. Without ties the failure probability is also ``>= alpha - 1/(n+1)``
(the range is not loose), up to frames where ``t_c f_c > H`` caps the range.
The guarantee is marginal over frames and per corridor, not simultaneous
over the corridors; the model ``f_c`` only shapes how the range adapts, any
``f_c`` keeps the guarantee. Frames of one episode are not exchangeable
with each other; calibrate on frames far enough apart (or on whole
episodes) for the assumption to be fair.

Two objectives (``ClearRangeConfig.objective``). The guarantee above is the
``"frames"`` one: per (frame, corridor) cell. Most cells hold no car, so a
cell-level 1 - alpha still leaves more than alpha of the *cars*
unaccounted (on the sandbox's validation mix with box-wise bounds, 0.117
of them, 0.255 in fog: docs/notes/2026-12-24-clear-range.md). The default
``"cars"`` instead controls the object-level risk by
conformal risk control (:func:`car_risk_factors`): ``t_c`` is the largest
factor with ``(sum_i U_i(t) + B) / (n + 1) <= alpha N``, where ``U_i(t)`` counts
the un-held visible cars of frame ``i`` inside the range, ``B`` bounds it and
``N`` is the mean number of visible cars per frame in the corridor; then in
expectation at most ``alpha`` of a corridor's visible cars lie un-held inside
its range (docs/design.md §5, the accounted share), with ``B`` and ``N``
plugged in from the conformal part.

Mondrian option (``mondrian_bins = B > 1``): per corridor, the range of the
nominal ranges ``f_c`` is cut into ``B`` bins at equal-count quantiles of
``f_c`` on the model part (so the edges do not depend on the conformal
part), and ``t_{c,b}`` is the lower quantile of the ratios within bin ``b``
(``k_b = floor(alpha (n_b + 1))``). Then the guarantee holds within each
bin, e.g. for the short-range (bad-condition) frames on their own, at the
price of fewer frames per quantile.

Sequence (SeqCRC)
-----------------
Following the sequential risk control of Andeol et al. (2025, "Conformal
Object Detection by Sequential Risk Control", arXiv 2505.24038), the score
threshold is controlled first and the clear range second, with the detections
below the threshold counted as unreported. Here each step uses its own part of
the calibration frames, drawn by a random permutation from the caller's
generator (``ClearRangeConfig.threshold_share``, ``model_share``; the rest
is the conformal part):

1. threshold part: :func:`choose_score_threshold` picks the largest
   ``lambda`` whose detected share of visible cars meets the target (with
   the conformal risk control correction by default, so that the expected
   detected share of a new frame is ``>= target``);
2. model part: ``f_c`` on the cars held at ``lambda``;
3. conformal part: ``t_c``.

Disjoint parts make each step's guarantee hold given the earlier steps'
output by the plain split-conformal argument (SeqCRC itself reuses one
calibration set for both steps, which needs its own, more involved argument);
the price is fewer frames per step. A threshold fixed in advance (``fit(...,
score_threshold=...)``) skips step 1 and its part.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal, NamedTuple

import numpy as np

from detector.boxes.geometry import boxes_to_corners
from detector.boxes.matching import match_by_centre_xz
from detector.conformal.calibrators import NotFittedError, SmallCalibrationSetWarning
from detector.errors import ConfigError
from detector.frames import ObjectLabels
from detector.metrics.kitti_eval import MAX_OCCLUSION, MAX_TRUNCATION, MIN_HEIGHT_PX

__all__ = [
    "DEFAULT_EDGES",
    "AccountedShare",
    "AccountedSummary",
    "CHECKPOINT_KEY",
    "CarMatch",
    "ClearRangeCalibrator",
    "ClearRangeConfig",
    "ClearRangeEntry",
    "FrameCars",
    "ObjectLevel",
    "ClearRangeNotFittedError",
    "ScoreThreshold",
    "VisibleCars",
    "accounted_share",
    "check_edges",
    "choose_score_threshold",
    "clear_depth",
    "clear_events",
    "corridor_index",
    "ego_corridor",
    "evaluate_accounted",
    "frame_cars",
    "lower_rank",
    "match_cars",
    "stack_frames",
    "visible_cars",
]

DEFAULT_EDGES: tuple[float, ...] = (-10.0, -6.0, -2.0, 2.0, 6.0, 10.0)
"""Corridor edges along camera x (right positive), metres: five 4 m lanes, ego lane central."""

_REQUIRED_COVER_M = 6.0
"""The corridors must cover camera x in [-6, 6] m (the ego lane and both neighbours)."""

_RANK_SLACK = 1e-9
"""alpha (n + 1) is often an integer that floating point lands a few ulps below."""

_IRLS_EPS = 1e-6
"""Residual floor (log metres) of the quantile regression's reweighting."""


class ClearRangeNotFittedError(NotFittedError):
    """The calibrator was used or saved before ``fit`` (or ``from_dict``)."""


# --------------------------------------------------------------------------- #
# Corridors
# --------------------------------------------------------------------------- #


def check_edges(edges: Sequence[float] | np.ndarray) -> tuple[float, ...]:
    """Validated corridor edges: finite, strictly increasing, covering camera x in [-6, 6] m."""
    values = tuple(float(e) for e in np.asarray(edges, dtype=np.float64).reshape(-1))
    array = np.asarray(values)
    if (
        array.size < 2
        or not np.all(np.isfinite(array))
        or np.any(np.diff(array) <= 0.0)
        or array[0] > -_REQUIRED_COVER_M
        or array[-1] < _REQUIRED_COVER_M
    ):
        raise ValueError(
            "edges must be at least two finite, strictly increasing camera-x values (metres) "
            f"with edges[0] <= -{_REQUIRED_COVER_M:g} and edges[-1] >= {_REQUIRED_COVER_M:g}, "
            f"got {tuple(edges)}"
        )
    return values


def corridor_index(x: np.ndarray, edges: Sequence[float] = DEFAULT_EDGES) -> np.ndarray:
    """(N,) camera x, metres -> (N,) int64 corridor ``j`` with ``e_j <= x < e_{j+1}``, -1 outside.

    NaN is outside every corridor.
    """
    e = np.asarray(check_edges(edges))
    values = np.asarray(x, dtype=np.float64).reshape(-1)
    index = np.searchsorted(e, values, side="right") - 1
    outside = ~((values >= e[0]) & (values < e[-1]))
    return np.where(outside, -1, index).astype(np.int64)


def ego_corridor(edges: Sequence[float] = DEFAULT_EDGES) -> int:
    """The corridor holding camera ``x = 0`` (the ego lane)."""
    return int(corridor_index(np.zeros(1), edges)[0])


# --------------------------------------------------------------------------- #
# Cars and their matches
# --------------------------------------------------------------------------- #


@dataclass(frozen=True)
class VisibleCars:
    """M visible cars over ``n_frames`` frames, one row per car (flat, frame by index).

    ``frame`` (M,) int64 in ``[0, n_frames)``; ``x``, ``z`` (M,) the car's
    point in the rectified camera frame, metres (z forward, > 0 for visible
    cars); ``match_score`` (M,) the score of the detection the honest rule
    matched to it with every reported detection taking part (``-inf`` when
    none); ``contained`` (M,) bool, whether that detection's bounds contain
    all 8 corners of the car (False when unmatched). Visibility (KITTI's
    moderate rule, scaled pixel thresholds) is decided by the caller: only
    visible cars are rows.
    """

    frame: np.ndarray
    x: np.ndarray
    z: np.ndarray
    match_score: np.ndarray
    contained: np.ndarray
    n_frames: int

    def __post_init__(self) -> None:
        if isinstance(self.n_frames, bool) or int(self.n_frames) != self.n_frames:
            raise ValueError(f"VisibleCars.n_frames must be an int >= 0, got {self.n_frames!r}")
        n = int(self.n_frames)
        if n < 0:
            raise ValueError(f"VisibleCars.n_frames must be an int >= 0, got {self.n_frames!r}")
        object.__setattr__(self, "n_frames", n)
        frame = np.asarray(self.frame).reshape(-1)
        m = len(frame)
        if m and (frame.dtype.kind not in "iu" or frame.min() < 0 or frame.max() >= n):
            raise ValueError(
                f"VisibleCars.frame must hold ints in [0, n_frames) = [0, {n}), got {frame}"
            )
        object.__setattr__(self, "frame", frame.astype(np.int64))
        for name in ("x", "z", "match_score"):
            array = np.asarray(getattr(self, name), dtype=np.float64).reshape(-1)
            if array.shape != (m,):
                raise ValueError(f"VisibleCars.{name} must have shape ({m},), got {array.shape}")
            object.__setattr__(self, name, array)
        if not (np.all(np.isfinite(self.x)) and np.all(np.isfinite(self.z))):
            raise ValueError("VisibleCars.x and VisibleCars.z must be finite")
        if np.any(np.isnan(self.match_score)) or np.any(self.match_score == np.inf):
            raise ValueError("VisibleCars.match_score must be a score or -inf (unmatched), not NaN")
        contained = np.asarray(self.contained).reshape(-1)
        if contained.shape != (m,) or contained.dtype != np.bool_:
            raise ValueError(
                f"VisibleCars.contained must be ({m},) bools, got {contained.shape} "
                f"{contained.dtype}"
            )
        object.__setattr__(self, "contained", contained & np.isfinite(self.match_score))

    def __len__(self) -> int:
        return len(self.frame)

    def detected(self, threshold: float) -> np.ndarray:
        """(M,) whether a detection scoring ``>= threshold`` is matched to the car."""
        return self.match_score >= threshold

    def held(self, threshold: float) -> np.ndarray:
        """(M,) detected at ``threshold`` and contained by its bounds."""
        return self.contained & self.detected(threshold)

    def select_frames(self, frames: np.ndarray) -> VisibleCars:
        """The cars of the (k,) frame indices ``frames``, renumbered ``0 .. k-1`` in that order."""
        frames = np.asarray(frames, dtype=np.int64).reshape(-1)
        new_index = np.full(self.n_frames, -1, dtype=np.int64)
        new_index[frames] = np.arange(len(frames))
        keep = new_index[self.frame] >= 0
        return VisibleCars(
            frame=new_index[self.frame[keep]],
            x=self.x[keep],
            z=self.z[keep],
            match_score=self.match_score[keep],
            contained=self.contained[keep],
            n_frames=len(frames),
        )

    @classmethod
    def from_frames(
        cls,
        x: Sequence[np.ndarray],
        z: Sequence[np.ndarray],
        match_score: Sequence[np.ndarray],
        contained: Sequence[np.ndarray],
    ) -> VisibleCars:
        """Flatten per-frame (m_i,) arrays into one table."""
        if not len(x) == len(z) == len(match_score) == len(contained):
            raise ValueError(
                "need one entry per frame in x, z, match_score, contained; got "
                f"{len(x)}, {len(z)}, {len(match_score)}, {len(contained)}"
            )
        counts = [len(np.asarray(v).reshape(-1)) for v in x]
        return cls(
            frame=np.repeat(np.arange(len(x), dtype=np.int64), counts),
            x=_concatenate(x, np.float64),
            z=_concatenate(z, np.float64),
            match_score=_concatenate(match_score, np.float64),
            contained=_concatenate(contained, np.bool_),
            n_frames=len(x),
        )


def _concatenate(parts: Sequence[np.ndarray], dtype: type) -> np.ndarray:
    if not len(parts):
        return np.zeros(0, dtype=dtype)
    return np.concatenate([np.asarray(p, dtype=dtype).reshape(-1) for p in parts])


class CarMatch(NamedTuple):
    """Per car (G,): ``detection`` matched (-1: none), its ``score`` (-inf: none), ``contained``."""

    detection: np.ndarray
    score: np.ndarray
    contained: np.ndarray


def match_cars(
    det_corners: np.ndarray,
    det_lower: np.ndarray,
    det_upper: np.ndarray,
    det_score: np.ndarray,
    car_corners: np.ndarray,
    max_centre_distance_m: float = 2.0,
) -> CarMatch:
    """The honest match of one frame: detections by descending score (stable), each to the
    nearest unmatched car with bird's-eye centre distance ``< max_centre_distance_m``.

    ``det_corners``, ``det_lower``, ``det_upper`` (K, 8, 3) mean corners and
    calibrated bounds, ``det_score`` (K,), ``car_corners`` (G, 8, 3) the
    visible cars' corners, all in the rectified camera frame (metres, KITTI
    devkit corner order). A centre is the mean of a box's corners in ``x, z``.
    ``contained``: all 24 corner coordinates of the car inside the matched
    detection's closed bounds.
    """
    if not (math.isfinite(max_centre_distance_m) and max_centre_distance_m > 0):
        raise ValueError(
            f"max_centre_distance_m must be finite and > 0 (metres), got {max_centre_distance_m}"
        )
    score = np.asarray(det_score, dtype=np.float64).reshape(-1)
    k = len(score)
    corners = np.asarray(det_corners, dtype=np.float64).reshape(k, 8, 3)
    lower = np.asarray(det_lower, dtype=np.float64).reshape(k, 8, 3)
    upper = np.asarray(det_upper, dtype=np.float64).reshape(k, 8, 3)
    cars = np.asarray(car_corners, dtype=np.float64)
    cars = cars.reshape(len(cars) if cars.size else 0, 8, 3)
    g = len(cars)
    detection = np.full(g, -1, dtype=np.int64)
    if k and g:
        det_to_car = match_by_centre_xz(
            corners.mean(axis=1)[:, [0, 2]],
            score,
            cars.mean(axis=1)[:, [0, 2]],
            max_centre_distance_m,
        )
        hit = det_to_car >= 0
        detection[det_to_car[hit]] = np.flatnonzero(hit)
    matched = detection >= 0
    out_score = np.full(g, -np.inf)
    out_score[matched] = score[detection[matched]]
    contained = np.zeros(g, dtype=bool)
    if matched.any():
        rows = detection[matched]
        inside = (cars[matched] >= lower[rows]) & (cars[matched] <= upper[rows])
        contained[matched] = inside.reshape(len(rows), 24).all(axis=1)
    return CarMatch(detection=detection, score=out_score, contained=contained)


# --------------------------------------------------------------------------- #
# Step 1: the score threshold
# --------------------------------------------------------------------------- #


class ScoreThreshold(NamedTuple):
    """Result of :func:`choose_score_threshold`.

    ``threshold`` the chosen ``lambda`` (``-inf``: every reported detection;
    never above a matched score that is needed); ``detected_share`` the pooled
    share of the part's visible cars matched at ``lambda``;
    ``frame_detected_share`` the mean over the part's frames of each frame's
    detected share (1 for a frame without visible cars), the quantity the
    ``"crc"`` rule controls in expectation; ``risk_bound`` the
    bound on the expected per-frame missed share the rule certified
    (``(sum_i L_i + 1) / (n + 1)`` for ``"crc"``, the plain mean for
    ``"empirical"``); ``feasible`` whether it meets ``1 - target``.
    """

    threshold: float
    detected_share: float
    frame_detected_share: float
    risk_bound: float
    feasible: bool


def choose_score_threshold(
    match_score: np.ndarray,
    frame: np.ndarray,
    n_frames: int,
    target_detected_share: float,
    *,
    rule: Literal["crc", "empirical"] = "crc",
) -> ScoreThreshold:
    """The largest score threshold ``lambda`` keeping the detected share of visible cars.

    ``match_score`` (M,) per visible car the score of its matched detection
    (``-inf`` if none), ``frame`` (M,) its frame in ``[0, n_frames)``. A car
    is detected at ``lambda`` when ``match_score >= lambda``. Per frame the
    loss ``L_i(lambda)`` is its share of visible cars not detected (0 for a
    frame without visible cars); it is bounded by 1 and non-decreasing in
    ``lambda``. ``"crc"`` (conformal risk control, Angelopoulos et al. 2024)
    picks the largest ``lambda`` with ``(sum_i L_i(lambda) + 1) / (n + 1) <=
    1 - target``, so that for an exchangeable new frame
    ``E[detected share] >= target``; ``"empirical"`` the largest with
    ``mean_i L_i(lambda) <= 1 - target`` (no guarantee).

    The candidates are the matched scores themselves (the losses only change
    there). If none is feasible, the lowest (``-inf`` when no car is matched)
    is returned with ``feasible=False`` and a warning: the detector misses too
    many cars for the target whatever its threshold.
    """
    if not 0.0 < target_detected_share < 1.0:
        raise ValueError(
            f"target_detected_share must lie in the open interval (0, 1), "
            f"got {target_detected_share!r}"
        )
    if rule not in ("crc", "empirical"):
        raise ValueError(f"rule must be 'crc' or 'empirical', got {rule!r}")
    if isinstance(n_frames, bool) or int(n_frames) != n_frames or n_frames < 1:
        raise ValueError(f"n_frames must be an int >= 1, got {n_frames!r}")
    n = int(n_frames)
    scores = np.asarray(match_score, dtype=np.float64).reshape(-1)
    frames = np.asarray(frame, dtype=np.int64).reshape(-1)
    if frames.shape != scores.shape:
        raise ValueError(
            f"frame must have the shape of match_score, got {frames.shape} and {scores.shape}"
        )
    if len(frames) and (frames.min() < 0 or frames.max() >= n):
        raise ValueError(f"frame must hold ints in [0, n_frames) = [0, {n})")
    if np.any(np.isnan(scores)):
        raise ValueError("match_score must be a score or -inf (unmatched), not NaN")
    visible = np.bincount(frames, minlength=n).astype(np.float64)
    weight = np.where(visible > 0, 1.0 / np.maximum(visible, 1.0), 0.0)[frames]  # per car
    matched = np.isfinite(scores)
    candidates = np.unique(scores[matched])  # ascending
    # Loss at lambda = candidates[j]: cars with score < lambda are missed.
    # sum_i L_i(lambda) = sum over cars with score < lambda (or unmatched) of weight.
    unmatched_loss = float(weight[~matched].sum())
    order = np.argsort(scores[matched], kind="stable")
    sorted_scores = scores[matched][order]
    cum = np.concatenate([[0.0], np.cumsum(weight[matched][order])])
    below = np.searchsorted(sorted_scores, candidates, side="left")
    total_loss = unmatched_loss + cum[below]  # (J,)
    total_cars = max(len(scores), 1)
    if rule == "crc":
        risk = (total_loss + 1.0) / (n + 1.0)
    else:
        risk = total_loss / n
    limit = 1.0 - float(target_detected_share)
    ok = np.flatnonzero(risk <= limit + _RANK_SLACK)
    if len(candidates) == 0:
        lowest_risk = (unmatched_loss + 1.0) / (n + 1.0) if rule == "crc" else unmatched_loss / n
        feasible = lowest_risk <= limit + _RANK_SLACK
        if not feasible:
            warnings.warn(
                "choose_score_threshold: no visible car is matched; the detected-share target "
                f"{target_detected_share} is out of reach",
                UserWarning,
                stacklevel=2,
            )
        return ScoreThreshold(
            -np.inf,
            0.0 if len(scores) else 1.0,
            1.0 - unmatched_loss / n,
            lowest_risk,
            bool(feasible),
        )
    if len(ok) == 0:
        warnings.warn(
            f"choose_score_threshold: even the lowest threshold misses too many cars for "
            f"the target {target_detected_share} (risk bound {risk[0]:.4f} > {limit:.4f}); "
            "keeping every reported detection",
            UserWarning,
            stacklevel=2,
        )
        j = 0
    else:
        # The risk is non-decreasing in lambda, so the feasible set is a prefix.
        j = int(ok[-1])
    lam = float(candidates[j])
    share = float(np.sum(scores >= lam)) / total_cars if len(scores) else 1.0
    frame_share = 1.0 - float(total_loss[j]) / n
    return ScoreThreshold(lam, share, frame_share, float(risk[j]), bool(len(ok)))


# --------------------------------------------------------------------------- #
# Scores of the clear range
# --------------------------------------------------------------------------- #


def _check_horizon(horizon_m: float) -> float:
    if not (math.isfinite(horizon_m) and horizon_m > 0):
        raise ValueError(f"horizon_m must be finite and > 0 (metres), got {horizon_m!r}")
    return float(horizon_m)


def clear_depth(
    cars: VisibleCars,
    held: np.ndarray,
    edges: Sequence[float] = DEFAULT_EDGES,
    horizon_m: float = 80.0,
) -> np.ndarray:
    """(n_frames, C) ``D = min(d*, H)``: depth z of the nearest un-held car per corridor, metres.

    ``held`` (M,) bools per car; cars outside every corridor are ignored;
    ``H`` where a corridor has no un-held car (or only beyond ``H``).
    """
    horizon = _check_horizon(horizon_m)
    e = check_edges(edges)
    c = len(e) - 1
    held = np.asarray(held, dtype=bool).reshape(-1)
    if held.shape != (len(cars),):
        raise ValueError(f"held must have shape ({len(cars)},), got {held.shape}")
    corridor = corridor_index(cars.x, e)
    keep = (corridor >= 0) & ~held
    out = np.full(cars.n_frames * c, horizon)
    np.minimum.at(out, cars.frame[keep] * c + corridor[keep], np.minimum(cars.z[keep], horizon))
    return out.reshape(cars.n_frames, c)


def clear_events(
    cars: VisibleCars,
    held: np.ndarray,
    clear_range: np.ndarray,
    edges: Sequence[float] = DEFAULT_EDGES,
) -> np.ndarray:
    """(n_frames, C) bools: no un-held car in corridor c of frame i has ``z < clear_range[i, c]``.

    ``clear_range`` (n_frames, C) metres, each at most the horizon it was
    fitted with (true of :meth:`ClearRangeCalibrator.predict`). This is the
    event whose probability the calibration guarantees.
    """
    ranges = np.asarray(clear_range, dtype=np.float64)
    c = len(check_edges(edges)) - 1
    if ranges.shape != (cars.n_frames, c):
        raise ValueError(f"clear_range must have shape ({cars.n_frames}, {c}), got {ranges.shape}")
    held = np.asarray(held, dtype=bool).reshape(-1)
    if held.shape != (len(cars),):
        raise ValueError(f"held must have shape ({len(cars)},), got {held.shape}")
    corridor = corridor_index(cars.x, edges)
    keep = (corridor >= 0) & ~held
    violated = np.zeros(cars.n_frames * c, dtype=bool)
    rows = cars.frame[keep] * c + corridor[keep]
    violated[rows[cars.z[keep] < ranges.reshape(-1)[rows]]] = True
    return ~violated.reshape(cars.n_frames, c)


def lower_rank(n: int | np.ndarray, alpha: float) -> np.ndarray:
    """Rank ``k = floor(alpha (n + 1))`` of the split-conformal lower quantile (0: none)."""
    return np.floor(alpha * (np.asarray(n, dtype=np.float64) + 1.0) + _RANK_SLACK).astype(np.int64)


def car_risk_factors(
    cars: VisibleCars,
    held: np.ndarray,
    nominal: np.ndarray,
    alpha: float,
    edges: Sequence[float] = DEFAULT_EDGES,
    horizon_m: float = 80.0,
    min_nominal_m: float = 1.0,
) -> np.ndarray:
    """(C,) the largest factors ``t_c`` whose ranges leave at most ``alpha`` of the cars out.

    Conformal risk control (Angelopoulos et al. 2024) of the loss
    ``U_i(t)``: the number of un-held visible cars of frame ``i`` in corridor
    ``c`` with ``z < min(H, t f_c(phi_i))``, which grows with ``t``. With
    ``n`` frames, ``B`` the most visible cars any of them holds in the
    corridor (the loss's bound, taken from these frames) and ``N`` their mean
    count of visible cars there, ``t_c`` is the largest ``t`` with
    ``(sum_i U_i(t) + B) / (n + 1) <= alpha N``; then, for an exchangeable new
    frame, ``E[U_new] <= alpha E[N]`` up to the plug-in of ``B`` and ``N``:
    in expectation at most ``alpha`` of the visible cars in the corridor lie
    un-held inside its range (the object-level accounted share). When every
    un-held car may be inside, ``horizon_m / min_nominal_m`` (the range is the horizon).

    ``held`` (M,) per car; ``nominal`` (n_frames, C) ``f_c(phi_i)``, metres.
    """
    e = check_edges(edges)
    c_count = len(e) - 1
    held = np.asarray(held, dtype=bool).reshape(-1)
    nominal = np.asarray(nominal, dtype=np.float64)
    if nominal.shape != (cars.n_frames, c_count):
        raise ValueError(
            f"nominal must have shape ({cars.n_frames}, {c_count}), got {nominal.shape}"
        )
    corridor = corridor_index(cars.x, e)
    n = cars.n_frames
    out = np.zeros(c_count)
    for c in range(c_count):
        in_c = corridor == c
        per_frame = np.bincount(cars.frame[in_c], minlength=n)
        bound = float(per_frame.max()) if n else 0.0
        budget = alpha * float(per_frame.mean()) * (n + 1) - bound
        out_cars = in_c & ~held & (cars.z < horizon_m)
        ratios = np.sort(cars.z[out_cars] / nominal[cars.frame[out_cars], c])
        if budget < 0:
            out[c] = 0.0  # even no car inside the range breaks the bound: certify nothing
        elif int(budget) >= len(ratios):
            # Any range will do: the factor that takes every nominal range to the horizon.
            out[c] = horizon_m / min_nominal_m
        else:
            # t at the (K+1)-th smallest ratio leaves K = floor(budget) cars inside.
            out[c] = float(ratios[int(budget)])
    return out


def _lower_quantile(values: np.ndarray, alpha: float) -> float:
    k = int(lower_rank(len(values), alpha))
    if k < 1:
        return 0.0
    return float(np.partition(values, k - 1)[k - 1])


def _fit_quantile_regression(
    design: np.ndarray, target: np.ndarray, level: float, ridge: float, iterations: int
) -> np.ndarray:
    """(n, P) design (column 0 the intercept), (n,) target -> (P,) coefficients.

    Minimises ``sum_i rho_level(y_i - x_i b) + ridge * |b[1:]|^2`` approximately
    by iteratively reweighted least squares (weights ``level / |r|`` above,
    ``(1 - level) / |r|`` below, ``|r|`` floored), from the least-squares fit.
    Deterministic.
    """
    p = design.shape[1]
    penalty = np.full(p, ridge)
    penalty[0] = 0.0
    gram = design.T @ design + np.diag(penalty + 1e-12)
    coef = np.linalg.solve(gram, design.T @ target)
    for _ in range(iterations):
        residual = target - design @ coef
        w = np.where(residual > 0, level, 1.0 - level) / np.maximum(np.abs(residual), _IRLS_EPS)
        wd = design * w[:, None]
        new = np.linalg.solve(design.T @ wd + np.diag(penalty + 1e-12), wd.T @ target)
        if np.max(np.abs(new - coef)) < 1e-10:
            coef = new
            break
        coef = new
    return coef


def nearest_centre(x: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """(n, F) points, (k, F) centres -> (n,) int index of each point's nearest centre
    (Euclidean; the lower index on a tie)."""
    distance = ((x[:, None, :] - centres[None, :, :]) ** 2).sum(axis=2)  # (n, k)
    return np.argmin(distance, axis=1)


def kmeans_centres(
    x: np.ndarray, k: int, rng: np.random.Generator, restarts: int = 10, iterations: int = 100
) -> np.ndarray:
    """(n, F) points -> (k, F) k-means centres, the best (least within-group squared
    distance) of ``restarts`` runs, each seeded by k-means++ from ``rng`` and iterated
    (Lloyd) until no point changes group, at most ``iterations`` times. A centre left
    without points keeps its place. Deterministic for a generator state; restarts,
    as in scikit-learn's ``n_init``, because one seeding often settles in a local
    optimum that splits a large group and merges two small ones."""
    x = np.asarray(x, dtype=np.float64)
    n = len(x)
    if n == 0 or k < 1 or restarts < 1:
        raise ValueError(
            f"k-means needs n >= 1 points, k >= 1, restarts >= 1; got {n}, {k}, {restarts}"
        )
    best, best_inertia = None, np.inf
    for _ in range(restarts):
        centres = _lloyd(x, _kmeans_plus_plus(x, k, rng), iterations)
        inertia = float(((x - centres[nearest_centre(x, centres)]) ** 2).sum())
        if inertia < best_inertia:
            best, best_inertia = centres, inertia
    assert best is not None
    return best


def _kmeans_plus_plus(x: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    n = len(x)
    centres = [x[int(rng.integers(n))]]
    for _ in range(k - 1):
        d2 = ((x[:, None, :] - np.asarray(centres)[None]) ** 2).sum(axis=2).min(axis=1)
        total = d2.sum()
        pick = int(rng.integers(n)) if total <= 0 else int(rng.choice(n, p=d2 / total))
        centres.append(x[pick])
    return np.asarray(centres)


def _lloyd(x: np.ndarray, centres: np.ndarray, iterations: int) -> np.ndarray:
    out = centres.copy()
    label = nearest_centre(x, out)
    for _ in range(iterations):
        for j in range(len(out)):
            members = label == j
            if members.any():
                out[j] = x[members].mean(axis=0)
        new = nearest_centre(x, out)
        if np.array_equal(new, label):
            break
        label = new
    return out


# --------------------------------------------------------------------------- #
# The calibrator
# --------------------------------------------------------------------------- #


@dataclass(frozen=True)
class ClearRangeConfig:
    """How :class:`ClearRangeCalibrator` fits the clear range (metres, camera frame)."""

    alpha: float = 0.1
    """Per-corridor probability that an un-held car lies inside the range, in (0, 1)."""
    edges: tuple[float, ...] = DEFAULT_EDGES
    """Corridor edges along camera x, strictly increasing, covering [-6, 6] m."""
    horizon_m: float = 80.0
    """Largest range ever certified (depths beyond count as clear), metres, > 0."""
    target_detected_share: float | None = 0.93
    """Step 1's target detected share of visible cars, in (0, 1); None skips step 1
    (every reported detection counts, unless ``fit`` is given a threshold)."""
    threshold_rule: Literal["crc", "empirical"] = "crc"
    """How step 1 controls the share (see :func:`choose_score_threshold`)."""
    threshold_share: float = 0.3
    """Share of the calibration frames for step 1, in (0, 1) (unused when it is skipped)."""
    model_share: float = 0.3
    """Share of the calibration frames for the range model, in (0, 1); with
    ``threshold_share`` below 1 in sum; the rest is the conformal part."""
    min_nominal_m: float = 1.0
    """Floor on the nominal range ``f_c``, metres, in (0, horizon_m]."""
    ridge: float = 1e-3
    """Ridge penalty on the standardised slopes of the range model, >= 0."""
    iterations: int = 100
    """Reweighting steps of the quantile regression, int >= 1."""
    mondrian_bins: int = 3
    """Mondrian bins with their own conformal factor, int >= 1 (1: none)."""
    mondrian_by: Literal["range", "condition"] = "range"
    """What the bins split. ``"range"``: each corridor's nominal range at its quantiles
    on the model part. ``"condition"``: groups of frames by their condition features,
    the same for every corridor (:func:`kmeans_centres`, the best of 10 k-means++
    seedings drawn from ``fit``'s generator, on the model part's standardised
    features), so that the factor of,
    say, fog-like frames is fitted on fog-like frames alone and the guarantee holds
    per group, not only over the mix."""
    objective: Literal["cars", "frames"] = "cars"
    """What step 3 controls per corridor: ``"cars"``, the expected number of un-held
    visible cars inside the range against ``alpha`` times the expected number of
    visible cars (conformal risk control; the object-level accounted share), or
    ``"frames"``, the probability that any un-held car lies inside it (split
    conformal; stronger per frame, but most (frame, corridor) cells hold no car, so
    it leaves more of the cars unaccounted). Either takes Mondrian bins."""

    def __post_init__(self) -> None:
        if not 0.0 < self.alpha < 1.0:
            raise ConfigError(f"ClearRangeConfig.alpha must lie in (0, 1), got {self.alpha!r}")
        try:
            edges = check_edges(self.edges)
        except ValueError as error:
            raise ConfigError(f"ClearRangeConfig.edges: {error}") from None
        object.__setattr__(self, "edges", edges)
        if not (math.isfinite(self.horizon_m) and self.horizon_m > 0):
            raise ConfigError(
                "ClearRangeConfig.horizon_m must be finite and > 0 (metres), "
                f"got {self.horizon_m!r}"
            )
        target = self.target_detected_share
        if target is not None and not 0.0 < target < 1.0:
            raise ConfigError(
                f"ClearRangeConfig.target_detected_share must be None or lie in (0, 1), "
                f"got {target!r}"
            )
        if self.threshold_rule not in ("crc", "empirical"):
            raise ConfigError(
                "ClearRangeConfig.threshold_rule must be 'crc' or 'empirical', "
                f"got {self.threshold_rule!r}"
            )
        for name in ("threshold_share", "model_share"):
            value = getattr(self, name)
            if not 0.0 < value < 1.0:
                raise ConfigError(f"ClearRangeConfig.{name} must lie in (0, 1), got {value!r}")
        if not self.threshold_share + self.model_share < 1.0:
            raise ConfigError(
                "ClearRangeConfig.model_share must be < 1 - threshold_share "
                f"({1.0 - self.threshold_share:g}) so that a conformal part is left, "
                f"got {self.model_share!r}"
            )
        if not 0.0 < self.min_nominal_m <= self.horizon_m:
            raise ConfigError(
                f"ClearRangeConfig.min_nominal_m must lie in (0, horizon_m] = "
                f"(0, {self.horizon_m:g}] metres, got {self.min_nominal_m!r}"
            )
        if not (math.isfinite(self.ridge) and self.ridge >= 0):
            raise ConfigError(f"ClearRangeConfig.ridge must be finite and >= 0, got {self.ridge!r}")
        if self.mondrian_by not in ("range", "condition"):
            raise ConfigError(
                "ClearRangeConfig.mondrian_by must be 'range' or 'condition', "
                f"got {self.mondrian_by!r}"
            )
        if self.objective not in ("cars", "frames"):
            raise ConfigError(
                f"ClearRangeConfig.objective must be 'cars' or 'frames', got {self.objective!r}"
            )
        for name in ("iterations", "mondrian_bins"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ConfigError(f"ClearRangeConfig.{name} must be an int >= 1, got {value!r}")

    @property
    def n_corridors(self) -> int:
        return len(self.edges) - 1

    def to_dict(self) -> dict[str, Any]:
        return {
            "alpha": self.alpha,
            "edges": list(self.edges),
            "horizon_m": self.horizon_m,
            "target_detected_share": self.target_detected_share,
            "threshold_rule": self.threshold_rule,
            "threshold_share": self.threshold_share,
            "model_share": self.model_share,
            "min_nominal_m": self.min_nominal_m,
            "ridge": self.ridge,
            "iterations": self.iterations,
            "mondrian_bins": self.mondrian_bins,
            "mondrian_by": self.mondrian_by,
            "objective": self.objective,
        }

    @classmethod
    def from_dict(cls, state: Mapping[str, Any]) -> ClearRangeConfig:
        target = state["target_detected_share"]
        return cls(
            alpha=float(state["alpha"]),
            edges=tuple(float(e) for e in state["edges"]),
            horizon_m=float(state["horizon_m"]),
            target_detected_share=None if target is None else float(target),
            threshold_rule="empirical" if state["threshold_rule"] == "empirical" else "crc",
            threshold_share=float(state["threshold_share"]),
            model_share=float(state["model_share"]),
            min_nominal_m=float(state["min_nominal_m"]),
            ridge=float(state["ridge"]),
            iterations=int(state["iterations"]),
            mondrian_bins=int(state["mondrian_bins"]),
            # Fitted before condition groups existed: bins of the nominal range.
            mondrian_by="condition"
            if state.get("mondrian_by", "range") == "condition"
            else "range",
            # Fitted before the object-level objective existed: the per-frame one.
            objective="cars" if state.get("objective", "frames") == "cars" else "frames",
        )


def _split_sizes(n: int, shares: Sequence[float]) -> list[int]:
    """Part sizes for ``n`` frames: each share rounded, every part >= 1, the rest last."""
    sizes = [max(1, int(round(s * n))) for s in shares]
    rest = n - sum(sizes)
    if rest < 1:
        raise ValueError(
            f"{n} calibration frames are too few to split into {len(shares) + 1} parts "
            f"with shares {tuple(shares)} and a non-empty conformal part"
        )
    return [*sizes, rest]


@dataclass(eq=False)
class ClearRangeCalibrator:
    """The certified clear range of each corridor, fitted in sequence on calibration frames.

    ``fit`` runs the three steps of the module docstring; ``predict(phi)``
    gives ``R_c = min(H, t_c f_c(phi))`` per corridor. The fitted state is in
    ``to_dict()`` (JSON-able: floats, ints, strings, lists, None), rebuilt by
    ``from_dict``, for the checkpoint.

    Fitted attributes: ``score_threshold_`` (``-inf`` = every reported
    detection), ``feature_mean_``, ``feature_scale_`` (F,), ``coef_`` (C, F + 1)
    on ``[1, standardised phi]`` for ``log f``, ``bin_edges_`` (C, B - 1)
    interior edges of ``f`` in metres (``mondrian_by="range"``; (C, 0) otherwise),
    ``group_centres_`` (B, F) the condition groups' centres in standardised
    features (``mondrian_by="condition"``; (0, F) otherwise), ``t_`` (C, B), ``counts_`` (C, B)
    conformal frames per bin, ``part_sizes_`` (threshold, model, conformal)
    frames, ``detected_share_`` of step 1's part, ``feature_names_``.
    """

    config: ClearRangeConfig = ClearRangeConfig()

    kind = "clear_range"

    def __post_init__(self) -> None:
        if not isinstance(self.config, ClearRangeConfig):
            raise ValueError(
                f"ClearRangeCalibrator.config must be a ClearRangeConfig, got {self.config!r}"
            )
        self.score_threshold_: float = -np.inf
        self.feature_mean_: np.ndarray | None = None
        self.feature_scale_: np.ndarray | None = None
        self.coef_: np.ndarray | None = None
        self.bin_edges_: np.ndarray | None = None
        self.group_centres_: np.ndarray | None = None
        self.t_: np.ndarray | None = None
        self.counts_: np.ndarray | None = None
        self.part_sizes_: tuple[int, int, int] = (0, 0, 0)
        self.detected_share_: float = float("nan")
        self.feature_names_: tuple[str, ...] = ()

    @property
    def edges(self) -> tuple[float, ...]:
        """Corridor edges along camera x, metres."""
        return self.config.edges

    @property
    def n_corridors(self) -> int:
        return self.config.n_corridors

    # ----------------------------------------------------------------- fit

    def fit(
        self,
        cars: VisibleCars,
        phi: np.ndarray,
        rng: np.random.Generator,
        *,
        score_threshold: float | None = None,
        feature_names: Sequence[str] = (),
    ) -> ClearRangeCalibrator:
        """Fit threshold, range model and conformal factors on ``cars.n_frames`` frames.

        ``phi`` (n_frames, F) the frames' condition features; ``rng`` draws the
        split of the frames into the parts; ``score_threshold`` fixes
        ``lambda`` in advance (skipping step 1 and its part; the model part is
        then ``model_share / (1 - threshold_share)`` of the frames). Parts are
        rounded shares of ``n_frames``, each at least one frame, the
        conformal part the rest.
        """
        cfg = self.config
        if not isinstance(rng, np.random.Generator):
            raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        features = self._check_phi(phi, expected=None)
        n = cars.n_frames
        if features.shape[0] != n:
            raise ValueError(
                f"phi must have one row per frame, got {features.shape[0]} rows for {n} frames"
            )
        run_step1 = score_threshold is None and cfg.target_detected_share is not None
        order = rng.permutation(n)
        if run_step1:
            sizes = _split_sizes(n, (cfg.threshold_share, cfg.model_share))
        else:
            sizes = [0, *_split_sizes(n, (cfg.model_share / (1.0 - cfg.threshold_share),))]
        part_a = order[: sizes[0]]
        part_b = order[sizes[0] : sizes[0] + sizes[1]]
        part_c = order[sizes[0] + sizes[1] :]

        # Step 1: the score threshold.
        if run_step1:
            assert cfg.target_detected_share is not None
            sub = cars.select_frames(part_a)
            chosen = choose_score_threshold(
                sub.match_score,
                sub.frame,
                sub.n_frames,
                cfg.target_detected_share,
                rule=cfg.threshold_rule,
            )
            threshold = chosen.threshold
            detected_share = chosen.detected_share
        else:
            threshold = -np.inf if score_threshold is None else float(score_threshold)
            if math.isnan(threshold):
                raise ValueError("score_threshold must be a number or None, got NaN")
            detected_share = float("nan")

        depth = clear_depth(cars, cars.held(threshold), cfg.edges, cfg.horizon_m)  # (n, C)

        # Step 2: the nominal range model on part B.
        mean = features[part_b].mean(axis=0)
        scale = features[part_b].std(axis=0)
        scale = np.where(scale > 1e-12, scale, 1.0)
        self.feature_mean_, self.feature_scale_ = mean, scale
        design_b = self._design(features[part_b])
        coef = np.stack(
            [
                _fit_quantile_regression(
                    design_b, np.log(depth[part_b, c]), cfg.alpha, cfg.ridge, cfg.iterations
                )
                for c in range(cfg.n_corridors)
            ]
        )
        self.coef_ = coef
        nominal_b = self._nominal(features[part_b])  # (n_b, C)
        n_bins = cfg.mondrian_bins
        self.bin_edges_ = np.zeros((cfg.n_corridors, 0))
        self.group_centres_ = np.zeros((0, features.shape[1]))
        if n_bins > 1 and cfg.mondrian_by == "range":
            levels = np.arange(1, n_bins) / n_bins
            self.bin_edges_ = np.quantile(nominal_b, levels, axis=0).T.copy()  # (C, B - 1)
        elif n_bins > 1:
            self.group_centres_ = kmeans_centres(design_b[:, 1:], n_bins, rng)

        # Step 3: the conformal factors on part C.
        nominal_c = self._nominal(features[part_c])
        ratio = depth[part_c] / nominal_c
        bins = self._bins(nominal_c, features[part_c])
        t = np.zeros((cfg.n_corridors, n_bins))
        counts = np.zeros((cfg.n_corridors, n_bins), dtype=np.int64)
        if cfg.objective == "cars":
            # Per Mondrian bin of each corridor's nominal range, the risk control on the
            # part's frames of that bin (bins differ by corridor, so one pass per cell).
            for b in range(n_bins):
                for c in range(cfg.n_corridors):
                    rows = np.flatnonzero(bins[:, c] == b)
                    counts[c, b] = len(rows)
                    if len(rows) == 0:
                        continue
                    sub_c = cars.select_frames(part_c[rows])
                    t[c, b] = car_risk_factors(
                        sub_c,
                        sub_c.held(threshold),
                        nominal_c[rows],
                        cfg.alpha,
                        cfg.edges,
                        cfg.horizon_m,
                        cfg.min_nominal_m,
                    )[c]
        for c in range(cfg.n_corridors if cfg.objective == "frames" else 0):
            for b in range(n_bins):
                values = ratio[bins[:, c] == b, c]
                counts[c, b] = len(values)
                t[c, b] = _lower_quantile(values, cfg.alpha)
        short = lower_rank(counts, cfg.alpha) < 1
        if cfg.objective == "frames" and np.any(short):
            warnings.warn(
                f"ClearRangeCalibrator: {int(short.sum())} (corridor, bin) cells hold fewer "
                f"than {math.ceil(1.0 / cfg.alpha - 1.0 - _RANK_SLACK)} conformal frames "
                f"(counts {counts.tolist()}); their clear range is 0",
                SmallCalibrationSetWarning,
                stacklevel=2,
            )
        self.t_ = t
        self.counts_ = counts
        self.score_threshold_ = threshold
        self.detected_share_ = detected_share
        self.part_sizes_ = (sizes[0], sizes[1], sizes[2])
        self.feature_names_ = tuple(str(s) for s in feature_names)
        if self.feature_names_ and len(self.feature_names_) != features.shape[1]:
            raise ValueError(
                f"feature_names has {len(self.feature_names_)} names for "
                f"{features.shape[1]} features"
            )
        return self

    # ------------------------------------------------------------- predict

    def predict(self, phi: np.ndarray) -> np.ndarray:
        """(F,) or (n, F) condition features -> (C,) or (n, C) clear range per corridor, metres."""
        t, _ = self._require_fitted()
        features = self._check_phi(phi, expected=self._n_features())
        nominal = self._nominal(features)
        bins = self._bins(nominal, features)
        factor = t[np.arange(self.n_corridors)[None, :], bins]
        out = np.minimum(self.config.horizon_m, factor * nominal)
        return out[0] if np.ndim(phi) == 1 else out

    def nominal(self, phi: np.ndarray) -> np.ndarray:
        """(F,) or (n, F) -> (C,) or (n, C) the nominal range ``f_c(phi)``, metres."""
        self._require_fitted()
        features = self._check_phi(phi, expected=self._n_features())
        out = self._nominal(features)
        return out[0] if np.ndim(phi) == 1 else out

    def mondrian_bin(self, phi: np.ndarray) -> np.ndarray:
        """(F,) or (n, F) -> (C,) or (n, C) int Mondrian bin of each corridor (its nominal
        range's bin, or the frame's condition group)."""
        self._require_fitted()
        features = self._check_phi(phi, expected=self._n_features())
        out = self._bins(self._nominal(features), features)
        return out[0] if np.ndim(phi) == 1 else out

    def _n_features(self) -> int:
        assert self.coef_ is not None
        return self.coef_.shape[1] - 1

    def _require_fitted(self) -> tuple[np.ndarray, np.ndarray]:
        if self.t_ is None or self.coef_ is None:
            raise ClearRangeNotFittedError(
                "ClearRangeCalibrator is not fitted: call fit(cars, phi, rng) first (or from_dict)"
            )
        return self.t_, self.coef_

    @staticmethod
    def _check_phi(phi: np.ndarray, expected: int | None) -> np.ndarray:
        array = np.asarray(phi, dtype=np.float64)
        if array.ndim == 1:
            array = array[None, :]
        if array.ndim != 2:
            raise ValueError(f"phi must have shape (F,) or (n, F), got {np.shape(phi)}")
        if expected is not None and array.shape[1] != expected:
            raise ValueError(
                f"phi must have {expected} features (the fitted model's), got {array.shape[1]}"
            )
        if not np.all(np.isfinite(array)):
            raise ValueError("phi must be finite")
        return array

    def _design(self, features: np.ndarray) -> np.ndarray:
        assert self.feature_mean_ is not None and self.feature_scale_ is not None
        standard = (features - self.feature_mean_) / self.feature_scale_
        return np.concatenate([np.ones((len(features), 1)), standard], axis=1)

    def _nominal(self, features: np.ndarray) -> np.ndarray:
        assert self.coef_ is not None
        log_f = self._design(features) @ self.coef_.T  # (n, C)
        cfg = self.config
        return np.clip(np.exp(np.minimum(log_f, 700.0)), cfg.min_nominal_m, cfg.horizon_m)

    def _bins(self, nominal: np.ndarray, features: np.ndarray) -> np.ndarray:
        """(n, C) nominal ranges, (n, F) raw features -> (n, C) Mondrian bin per corridor."""
        assert self.bin_edges_ is not None
        if self.group_centres_ is not None and len(self.group_centres_):
            group = nearest_centre(self._design(features)[:, 1:], self.group_centres_)
            return np.repeat(group[:, None], nominal.shape[1], axis=1)
        if self.bin_edges_.shape[1] == 0:
            return np.zeros(nominal.shape, dtype=np.int64)
        return np.stack(
            [
                np.searchsorted(self.bin_edges_[c], nominal[:, c], side="right")
                for c in range(nominal.shape[1])
            ],
            axis=1,
        )

    # -------------------------------------------------------------- state

    def to_dict(self) -> dict[str, Any]:
        """The fitted state as plain JSON types (``score_threshold`` None for ``-inf``)."""
        t, coef = self._require_fitted()
        assert self.feature_mean_ is not None and self.feature_scale_ is not None
        assert self.bin_edges_ is not None and self.counts_ is not None
        threshold = self.score_threshold_
        return {
            "kind": self.kind,
            "config": self.config.to_dict(),
            "score_threshold": None if threshold == -np.inf else float(threshold),
            "feature_mean": self.feature_mean_.tolist(),
            "feature_scale": self.feature_scale_.tolist(),
            "coef": coef.tolist(),
            "bin_edges": self.bin_edges_.tolist(),
            "group_centres": [] if self.group_centres_ is None else self.group_centres_.tolist(),
            "t": t.tolist(),
            "counts": self.counts_.tolist(),
            "part_sizes": list(self.part_sizes_),
            "detected_share": None
            if math.isnan(self.detected_share_)
            else float(self.detected_share_),
            "feature_names": list(self.feature_names_),
        }

    @classmethod
    def from_dict(cls, state: Mapping[str, Any]) -> ClearRangeCalibrator:
        """Rebuild a fitted calibrator from :meth:`to_dict`'s output."""
        kind = state.get("kind")
        if kind != cls.kind:
            raise ValueError(f"state has kind {kind!r}, expected {cls.kind!r}")
        missing = [
            key
            for key in (
                "config",
                "score_threshold",
                "feature_mean",
                "feature_scale",
                "coef",
                "bin_edges",
                "t",
                "counts",
            )
            if key not in state
        ]
        if missing:
            raise ValueError(f"clear_range state is missing the entries {missing}")
        out = cls(ClearRangeConfig.from_dict(state["config"]))
        c, bins = out.n_corridors, out.config.mondrian_bins
        threshold = state["score_threshold"]
        out.score_threshold_ = -np.inf if threshold is None else float(threshold)
        out.feature_mean_ = np.asarray(state["feature_mean"], dtype=np.float64).reshape(-1)
        out.feature_scale_ = np.asarray(state["feature_scale"], dtype=np.float64).reshape(-1)
        f = len(out.feature_mean_)
        out.coef_ = np.asarray(state["coef"], dtype=np.float64).reshape(c, f + 1)
        by_range = out.config.mondrian_by == "range"
        out.bin_edges_ = np.asarray(state["bin_edges"], dtype=np.float64).reshape(
            c, bins - 1 if by_range else 0
        )
        groups = np.asarray(state.get("group_centres", []), dtype=np.float64)
        out.group_centres_ = groups.reshape(0 if by_range or bins == 1 else bins, f)
        out.t_ = np.asarray(state["t"], dtype=np.float64).reshape(c, bins)
        out.counts_ = np.asarray(state["counts"], dtype=np.int64).reshape(c, bins)
        sizes = [int(s) for s in state.get("part_sizes", (0, 0, 0))]
        out.part_sizes_ = (sizes[0], sizes[1], sizes[2])
        share = state.get("detected_share")
        out.detected_share_ = float("nan") if share is None else float(share)
        out.feature_names_ = tuple(str(s) for s in state.get("feature_names", ()))
        return out


# --------------------------------------------------------------------------- #
# Object-level evaluation
# --------------------------------------------------------------------------- #


@dataclass(frozen=True)
class AccountedSummary:
    """Object-level figures over a set of frames (docs/design.md §5).

    Shares are of the ``n_cars`` visible cars (NaN when there are none);
    ``detected_share`` NaN when no detected flags were given;
    ``median_ego_range_m`` the median over the ``n_frames`` frames of the
    ego corridor's clear range (the corridor holding camera x = 0), metres.
    """

    n_cars: int
    n_frames: int
    accounted_share: float
    detected_share: float
    held_share: float
    beyond_share: float
    median_ego_range_m: float
    ego_corridor: int

    def to_dict(self) -> dict[str, float]:
        return {key: float(value) for key, value in vars(self).items()}


class AccountedShare(NamedTuple):
    """Per car (M,) ``accounted`` flags and ``beyond`` (not held, at or past its range); summary."""

    accounted: np.ndarray
    beyond: np.ndarray
    summary: AccountedSummary


def accounted_share(
    frame: np.ndarray,
    x: np.ndarray,
    z: np.ndarray,
    held: np.ndarray,
    clear_range: np.ndarray,
    edges: Sequence[float] = DEFAULT_EDGES,
    *,
    detected: np.ndarray | None = None,
) -> AccountedShare:
    """Which visible cars are accounted for: held, or at ``z >=`` their corridor's clear range.

    ``frame`` (M,) int frame of each car in ``[0, n_frames)``; ``x``, ``z``
    (M,) rectified camera frame, metres; ``held`` (M,) bools; ``clear_range``
    (n_frames, C) metres per frame and corridor; ``detected`` (M,) bools,
    optional, for the detected share. A car outside every corridor is
    accounted only if held.
    """
    e = check_edges(edges)
    c = len(e) - 1
    ranges = np.asarray(clear_range, dtype=np.float64)
    if ranges.ndim != 2 or ranges.shape[1] != c:
        raise ValueError(f"clear_range must have shape (n_frames, {c}), got {ranges.shape}")
    n_frames = ranges.shape[0]
    frames = np.asarray(frame).reshape(-1)
    m = len(frames)
    if m and (frames.dtype.kind not in "iu" or frames.min() < 0 or frames.max() >= n_frames):
        raise ValueError(f"frame must hold ints in [0, n_frames) = [0, {n_frames})")
    frames = frames.astype(np.int64)
    xs = np.asarray(x, dtype=np.float64).reshape(-1)
    zs = np.asarray(z, dtype=np.float64).reshape(-1)
    held_flags = np.asarray(held).reshape(-1)
    for name, array in (("x", xs), ("z", zs), ("held", held_flags)):
        if array.shape != (m,):
            raise ValueError(f"{name} must have shape ({m},), got {array.shape}")
    if held_flags.dtype != np.bool_:
        raise ValueError(f"held must be bools, got {held_flags.dtype}")
    corridor = corridor_index(xs, e)
    inside = corridor >= 0
    beyond = np.zeros(m, dtype=bool)
    beyond[inside] = zs[inside] >= ranges[frames[inside], corridor[inside]]
    beyond &= ~held_flags
    accounted = held_flags | beyond
    if detected is not None:
        det = np.asarray(detected).reshape(-1)
        if det.shape != (m,) or det.dtype != np.bool_:
            raise ValueError(f"detected must be ({m},) bools, got {det.shape} {det.dtype}")
        detected_share = float(det.mean()) if m else float("nan")
    else:
        detected_share = float("nan")
    ego = ego_corridor(e)
    summary = AccountedSummary(
        n_cars=m,
        n_frames=n_frames,
        accounted_share=_share(accounted),
        detected_share=detected_share,
        held_share=_share(held_flags),
        beyond_share=_share(beyond),
        median_ego_range_m=float(np.median(ranges[:, ego])) if n_frames else float("nan"),
        ego_corridor=ego,
    )
    return AccountedShare(accounted=accounted, beyond=beyond, summary=summary)


def _share(flags: np.ndarray) -> float:
    return float(flags.mean()) if len(flags) else float("nan")


# --------------------------------------------------------------------------- #
# Frames of a split: visibility, per-frame matches, the checkpoint entry
# --------------------------------------------------------------------------- #

MODERATE = 1
"""Index of KITTI's moderate difficulty in ``detector.metrics.kitti_eval``'s threshold tuples."""


def visible_cars(labels: ObjectLabels, image_scale: float) -> np.ndarray:
    """(N,) bools: the label rows that are visible cars under KITTI's moderate rule.

    Type ``Car`` (any case; ``Van`` is not a car here), ``occluded <= 1``,
    ``truncated <= 0.30`` and 2D box height ``>= 25 px * image_scale``
    (the pixel threshold scaled with the image height, ``image_scale`` =
    height / 375, as the sandbox records it in ``meta/<id>.json``): the rows
    :mod:`detector.metrics.kitti_eval` counts at moderate difficulty.
    """
    if not (math.isfinite(image_scale) and image_scale > 0):
        raise ValueError(f"image_scale must be finite and > 0, got {image_scale!r}")
    height = labels.bbox[:, 3] - labels.bbox[:, 1]
    return (
        labels.of_class("Car")
        & (labels.occluded <= MAX_OCCLUSION[MODERATE])
        & (labels.truncated <= MAX_TRUNCATION[MODERATE])
        & (height >= MIN_HEIGHT_PX[MODERATE] * image_scale)
    )


class FrameCars(NamedTuple):
    """The visible cars of one frame (m,): their point ``x``, ``z`` (camera frame, metres,
    the label's bottom-face centre) and their honest match (:class:`CarMatch` fields)."""

    x: np.ndarray
    z: np.ndarray
    match_score: np.ndarray
    contained: np.ndarray


def frame_cars(
    labels: ObjectLabels,
    image_scale: float,
    det_corners: np.ndarray,
    det_lower: np.ndarray,
    det_upper: np.ndarray,
    det_score: np.ndarray,
    max_centre_distance_m: float = 2.0,
) -> FrameCars:
    """One frame's visible cars (:func:`visible_cars`) matched to its (K,) reported
    detections by :func:`match_cars` (corners and bounds (K, 8, 3), camera frame, metres)."""
    cars = labels.select(visible_cars(labels, image_scale))
    car_corners = boxes_to_corners(cars.boxes) if len(cars) else np.zeros((0, 8, 3))
    match = match_cars(
        det_corners, det_lower, det_upper, det_score, car_corners, max_centre_distance_m
    )
    return FrameCars(
        x=cars.location[:, 0].copy(),
        z=cars.location[:, 2].copy(),
        match_score=match.score,
        contained=match.contained,
    )


def stack_frames(frames: Sequence[FrameCars]) -> VisibleCars:
    """Per-frame :class:`FrameCars` -> one :class:`VisibleCars` table."""
    return VisibleCars.from_frames(
        [f.x for f in frames],
        [f.z for f in frames],
        [f.match_score for f in frames],
        [f.contained for f in frames],
    )


CHECKPOINT_KEY = "clear_range"
"""Key of the fitted clear range in a checkpoint's ``calibrators``."""


@dataclass(frozen=True)
class ClearRangeEntry:
    """A fitted :class:`ClearRangeCalibrator` with what its guarantee was fitted under.

    ``bounds`` the bounds calibrator kind whose boxes decided containment
    (``"coordinate"``, ``"boxwise"``, ``"mondrian"``); ``proposals`` the
    proposal source; ``config_score_threshold`` the detector's own score
    threshold at fit time. The reported detections the guarantee speaks of
    are those scoring ``>= fitted_threshold``.
    """

    calibrator: ClearRangeCalibrator
    bounds: str
    proposals: str
    config_score_threshold: float

    @property
    def fitted_threshold(self) -> float:
        """``max(config_score_threshold, lambda)``: the score the reported detections reach."""
        return max(self.config_score_threshold, self.calibrator.score_threshold_)

    def applies(self, bounds: str, proposals: str, score_threshold: float) -> bool:
        """Whether a detector so configured reports (a superset of held) detections the
        guarantee holds for: same bounds and proposals, a score threshold not above the
        fitted one (the detector then raises its own to ``fitted_threshold``)."""
        return (
            bounds == self.bounds
            and proposals == self.proposals
            and score_threshold <= self.fitted_threshold
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": "clear_range_entry",
            "calibrator": self.calibrator.to_dict(),
            "bounds": self.bounds,
            "proposals": self.proposals,
            "config_score_threshold": float(self.config_score_threshold),
        }

    @classmethod
    def from_dict(cls, state: Mapping[str, Any]) -> ClearRangeEntry:
        """Rebuild from :meth:`to_dict`; ``ValueError`` naming what is wrong."""
        if not isinstance(state, Mapping) or state.get("kind") != "clear_range_entry":
            raise ValueError("the clear_range entry is not a fitted clear range (kind mismatch)")
        missing = [
            k
            for k in ("calibrator", "bounds", "proposals", "config_score_threshold")
            if k not in state
        ]
        if missing:
            raise ValueError(f"the clear_range entry lacks {missing}")
        try:
            calibrator = ClearRangeCalibrator.from_dict(state["calibrator"])
        except (KeyError, TypeError, ConfigError) as exc:
            raise ValueError(f"bad clear_range calibrator state: {exc}") from None
        return cls(
            calibrator=calibrator,
            bounds=str(state["bounds"]),
            proposals=str(state["proposals"]),
            config_score_threshold=float(state["config_score_threshold"]),
        )


class ObjectLevel(NamedTuple):
    """:func:`evaluate_accounted`'s result: the per-car ``share`` and, per frame and
    corridor, ``clear_events`` (n_frames, C) bools, the event the calibration guarantees
    (:func:`clear_events`), whose mean per corridor should be ``>= 1 - alpha``."""

    share: AccountedShare
    clear_events: np.ndarray


def evaluate_accounted(
    frames: Sequence[FrameCars], clear_range: np.ndarray, edges: Sequence[float]
) -> ObjectLevel:
    """The object-level table of docs/design.md §5 over frames of reported detections.

    ``frames`` per frame its visible cars matched to the *reported* detections
    (:func:`frame_cars`); ``clear_range`` (n_frames, C) metres. Held: matched
    with all 8 corners inside the bounds; detected: matched.
    """
    cars = stack_frames(frames)
    matched = np.isfinite(cars.match_score)
    held = cars.contained & matched
    share = accounted_share(cars.frame, cars.x, cars.z, held, clear_range, edges, detected=matched)
    return ObjectLevel(share, clear_events(cars, held, np.asarray(clear_range), edges))
