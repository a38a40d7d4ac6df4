"""Split-conformal calibration of the detector's quantile corners (docs/design.md §4).

Training shapes the quantile corners ``Q_l, Q_h``; the coverage guarantee comes
from calibrating them on held-out objects. Every calibrator here has
``fit`` on calibration arrays and ``apply`` (``interval`` for ACI) on
predictions, and its fitted state round-trips through ``state_dict()`` /
``from_state_dict(d)`` (plain numpy arrays, floats, ints and strings, so that
the dict goes through both ``torch.save`` and ``np.savez``); ``load_calibrator``
dispatches on the dict's ``"kind"``.

Arrays
------
``lower``, ``upper``, ``y``: ``(n, D)`` per object, in the units of the target
(metres for corners, camera frame); ``(n, 8, 3)`` corner arrays (or any
``(n, ...)``) are flattened to ``(n, 24)`` and results come back in the shape
given. ``nmi``: ``(n,)`` raw NMI, clipped to ``[0, 1]`` where it selects a bin.

Conventions shared by all calibrators
-------------------------------------
- Conformity score of one coordinate (Romano et al. 2019, CQR):
  ``s = max(lo - y, y - hi)``; it is negative inside the raw interval.
- Finite-sample quantile: ``q`` = the ``k``-th smallest of ``n`` scores with
  ``k = ceil((n + 1)(1 - alpha))``. If ``k > n`` no finite ``q`` carries the
  guarantee, so ``q = +inf`` (infinite bounds) and a
  ``SmallCalibrationSetWarning`` states the ``n`` needed,
  ``min_calibration_size(alpha) = ceil(1 / alpha - 1)``.
- Calibrated bounds ``[lo - q, hi + q]``. ``q`` is negative when the raw
  intervals are too wide; where that would make an interval empty
  (``lo - q > hi + q``) it is returned as the zero-width interval at the raw
  midpoint. The empty set covers nothing and neither does a point (for
  continuous targets), so this keeps every coverage statement and keeps
  ``lower <= upper`` for the metrics downstream.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal, get_args

import numpy as np

from detector.errors import MCFFError

__all__ = [
    "CALIBRATION_KINDS",
    "AdaptiveConformal",
    "BoxwiseCQR",
    "Calibrator",
    "CoordinateCQR",
    "MondrianCQR",
    "NormalizedCQR",
    "NotFittedError",
    "SmallCalibrationSetWarning",
    "aci_error_bound",
    "boxwise_scores",
    "conformal_bounds",
    "conformal_quantile",
    "conformal_rank",
    "cqr_scores",
    "load_calibrator",
    "min_calibration_size",
    "nmi_bin_edges",
]

CalibrationKind = Literal[
    "coordinate", "boxwise", "normalized", "normalized_coordinate", "mondrian", "none"
]
"""Where a detector's bounds come from: a stored calibrator, or ``"none"`` (the raw
quantile corners)."""
CALIBRATION_KINDS: tuple[str, ...] = get_args(CalibrationKind)
"""The values of :data:`CalibrationKind`, for argument parsers and config checks
(light: importing them loads no torch)."""

# (n + 1)(1 - alpha) is often an integer in exact arithmetic (n = 9,
# alpha = 0.1) but lands a few ulps above it in floating point; without the
# slack ceil would pick one rank too many.
_RANK_SLACK = 1e-9


class NotFittedError(MCFFError, ValueError):
    """A calibrator was applied or saved before ``fit`` (or ``from_state_dict``)."""


class SmallCalibrationSetWarning(UserWarning):
    """Too few calibration samples for the requested alpha: the bounds are infinite."""


# --------------------------------------------------------------------------- #
# Pure functions
# --------------------------------------------------------------------------- #


def conformal_rank(n: int | np.ndarray, alpha: float) -> np.ndarray:
    """Rank ``k = ceil((n + 1)(1 - alpha))`` of the conformal quantile among ``n`` scores.

    Vectorised over ``n`` (any shape, int64 result). ``k > n`` means no finite
    quantile is valid; ``k < 1`` (only for ``alpha >= 1``, as ACI's ``alpha_t``
    may reach) means the empty set.
    """
    product = (np.asarray(n, dtype=np.float64) + 1.0) * (1.0 - alpha)
    return np.ceil(product - _RANK_SLACK).astype(np.int64)


def min_calibration_size(alpha: float) -> int:
    """Smallest ``n`` with a finite conformal quantile at level ``1 - alpha``.

    ``ceil((n + 1)(1 - alpha)) <= n  <=>  n >= (1 - alpha) / alpha``; 9 for
    ``alpha = 0.1``, 19 for ``alpha = 0.05``.
    """
    alpha = _check_alpha(alpha)
    n = max(1, math.ceil((1.0 - alpha) / alpha - _RANK_SLACK))
    # The closed form and the rank rule share their rounding slack; step to
    # the exact boundary of the rank rule in case they ever disagree.
    while int(conformal_rank(n, alpha)) > n:
        n += 1
    while n > 1 and int(conformal_rank(n - 1, alpha)) <= n - 1:
        n -= 1
    return n


def cqr_scores(lower: np.ndarray, upper: np.ndarray, y: np.ndarray) -> np.ndarray:
    """CQR conformity scores ``s = max(lower - y, y - upper)`` (Romano et al. 2019, eq. 6).

    Elementwise on arrays of one shape; negative inside ``[lower, upper]``,
    positive by the distance to the interval outside it.
    """
    return np.maximum(lower - y, y - upper)


def boxwise_scores(scores: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """Simultaneous score ``max_d s_d / w_d``: (n, D) CQR scores, (D,) scale -> (n,).

    ``y`` lies in ``[lo - q w, hi + q w]`` in every coordinate at once iff
    this score is ``<= q`` (for ``w > 0``).
    """
    return np.max(scores / scale, axis=-1)


def _rank_quantile(scores: np.ndarray, k: int) -> np.ndarray:
    """``k``-th smallest of (n, ...) scores along axis 0; +inf if ``k > n``, -inf if ``k < 1``."""
    n = scores.shape[0]
    if k > n:
        return np.full(scores.shape[1:], np.inf)
    if k < 1:
        return np.full(scores.shape[1:], -np.inf)
    # np.partition, not np.quantile: the guarantee needs the order statistic
    # itself, and interpolating below it loses up to 1/(n + 1) of coverage.
    return np.partition(scores, k - 1, axis=0)[k - 1]


def conformal_quantile(scores: np.ndarray, alpha: float) -> np.ndarray:
    """Finite-sample conformal quantile of (n, ...) scores along axis 0 -> (...).

    The ``ceil((n + 1)(1 - alpha))``-th smallest score, ``+inf`` when that rank
    exceeds ``n`` (Vovk et al. 2005; Romano et al. 2019, Theorem 1). Emits no
    warning: the calibrators do, with the context to say what is infinite.
    """
    alpha = _check_alpha(alpha)
    scores = np.asarray(scores, dtype=np.float64)
    if scores.ndim < 1 or scores.shape[0] == 0:
        raise ValueError(f"scores must have at least one sample along axis 0, got {scores.shape}")
    return _rank_quantile(scores, int(conformal_rank(scores.shape[0], alpha)))


def conformal_bounds(
    lower: np.ndarray, upper: np.ndarray, offset: np.ndarray | float
) -> tuple[np.ndarray, np.ndarray]:
    """``[lower - offset, upper + offset]``, broadcast; empty intervals become midpoints.

    ``offset`` may be ``+inf`` (infinite bounds) or ``-inf`` (the empty set,
    returned as the zero-width interval at ``(lower + upper) / 2``), as may any
    negative offset that would make ``lower - offset > upper + offset``.
    """
    new_lower = lower - offset
    new_upper = upper + offset
    crossed = new_lower > new_upper
    if np.any(crossed):
        mid = np.broadcast_to(0.5 * (lower + upper), crossed.shape)
        new_lower = np.where(crossed, mid, new_lower)
        new_upper = np.where(crossed, mid, new_upper)
    return new_lower, new_upper


def aci_error_bound(
    alpha: float, gamma: float, n_steps: int, alpha_init: float | None = None
) -> float:
    """Gibbs & Candes (2021), Prop. 4.1, the long-run ACI error bound::

        |mean_t err_t - alpha| <= (max(a1, 1 - a1) + gamma) / (gamma T)

    Holds for every sequence whatsoever (no exchangeability), with
    ``a1 = alpha_init`` (default ``alpha``) and ``T = n_steps``.
    """
    if n_steps < 1:
        raise ValueError(f"n_steps must be >= 1, got {n_steps}")
    a1 = alpha if alpha_init is None else alpha_init
    return (max(a1, 1.0 - a1) + gamma) / (gamma * n_steps)


def nmi_bin_edges(nmi: np.ndarray, max_bins: int, min_count: int) -> tuple[float, ...]:
    """Interior NMI bin edges at equal-count quantiles of ``clip(nmi, 0, 1)``, (n,) -> tuple.

    At most ``max_bins`` bins and about ``min_count`` samples in each (fewer
    bins when ``n < max_bins * min_count``; ties may leave a bin short). Pick
    the edges on data other than the calibration set (e.g. the training
    split): edges chosen on the calibration set make bin membership depend on
    it, and the per-bin guarantee is then only approximate.
    """
    if max_bins < 1:
        raise ValueError(f"max_bins must be >= 1, got {max_bins}")
    if min_count < 1:
        raise ValueError(f"min_count must be >= 1, got {min_count}")
    values = np.clip(_finite_vector("nmi", nmi), 0.0, 1.0)
    n_bins = max(1, min(max_bins, values.size // min_count))
    if n_bins == 1:
        return ()
    edges = np.unique(np.quantile(values, np.arange(1, n_bins) / n_bins))
    return tuple(float(e) for e in edges if 0.0 < e < 1.0)


# --------------------------------------------------------------------------- #
# Validation
# --------------------------------------------------------------------------- #


def _check_alpha(alpha: float, name: str = "alpha") -> float:
    if isinstance(alpha, bool) or not isinstance(alpha, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a float in the open interval (0, 1), got {alpha!r}")
    value = float(alpha)
    if not 0.0 < value < 1.0:  # also rejects NaN
        raise ValueError(f"{name} must be in the open interval (0, 1), got {alpha!r}")
    return value


def _check_positive(name: str, value: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a positive float, got {value!r}")
    out = float(value)
    if not (math.isfinite(out) and out > 0.0):
        raise ValueError(f"{name} must be finite and > 0, got {value!r}")
    return out


def _check_finite(name: str, array: np.ndarray) -> None:
    bad = ~np.isfinite(array)
    if np.any(bad):
        first = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(
            f"{name} contains {int(bad.sum())} NaN or infinite entries (first at index {first})"
        )


def _finite_vector(name: str, value: np.ndarray) -> np.ndarray:
    array = np.asarray(value, dtype=np.float64)
    if array.ndim != 1:
        raise ValueError(f"{name} must have shape (n,), got {array.shape}")
    _check_finite(name, array)
    return array


def _as_objects(name: str, value: np.ndarray) -> np.ndarray:
    array = np.asarray(value, dtype=np.float64)
    if array.ndim < 2:
        raise ValueError(f"{name} must have shape (n, D) or (n, 8, 3), got {array.shape}")
    if math.prod(array.shape[1:]) == 0:
        raise ValueError(f"{name} must have at least one coordinate per object, got {array.shape}")
    _check_finite(name, array)
    return array


@dataclass(frozen=True)
class _Batch:
    """Validated inputs flattened to (n, D), and the shape to give results back in."""

    lower: np.ndarray
    upper: np.ndarray
    y: np.ndarray | None
    shape: tuple[int, ...]


def _batch(lower: np.ndarray, upper: np.ndarray, y: np.ndarray | None = None) -> _Batch:
    lo = _as_objects("lower", lower)
    hi = _as_objects("upper", upper)
    if lo.shape != hi.shape:
        raise ValueError(
            f"lower and upper must have the same shape, got lower {lo.shape} and upper {hi.shape}"
        )
    crossed = lo > hi
    if np.any(crossed):
        first = tuple(int(i) for i in np.argwhere(crossed)[0])
        raise ValueError(
            f"lower exceeds upper at {int(crossed.sum())} entries (first at index {first})"
        )
    target = None
    if y is not None:
        target = _as_objects("y", y)
        if target.shape != lo.shape:
            raise ValueError(
                f"y must have the shape of lower and upper, got y {target.shape} "
                f"and lower {lo.shape}"
            )
    shape = lo.shape
    # reshape(n, -1) fails for n = 0, which a frame without detections gives.
    flat = (shape[0], math.prod(shape[1:]))
    return _Batch(
        lower=lo.reshape(flat),
        upper=hi.reshape(flat),
        y=None if target is None else target.reshape(flat),
        shape=shape,
    )


def _calibration_batch(lower: np.ndarray, upper: np.ndarray, y: np.ndarray) -> _Batch:
    batch = _batch(lower, upper, y)
    if batch.shape[0] == 0:
        raise ValueError("the calibration set is empty: fit needs at least one object")
    return batch


def _check_width(batch: _Batch, n_coordinates: int, owner: str) -> None:
    if batch.lower.shape[1] != n_coordinates:
        raise ValueError(
            f"{owner} was fitted on {n_coordinates} coordinates per object, but lower has "
            f"shape {batch.shape} ({batch.lower.shape[1]} coordinates per object)"
        )


def _check_nmi(nmi: np.ndarray, n: int) -> np.ndarray:
    values = _finite_vector("nmi", nmi)
    if values.shape[0] != n:
        raise ValueError(
            f"nmi must have one value per object, got nmi {values.shape} for {n} objects"
        )
    return values


def _calibration_scale(batch: _Batch, floor: float, scale: np.ndarray | None) -> np.ndarray:
    """(D,) box-wise scale: given, or the calibration median of ``upper - lower`` floored."""
    n_coordinates = batch.lower.shape[1]
    if scale is None:
        return np.maximum(np.median(batch.upper - batch.lower, axis=0), floor)
    out = np.asarray(scale, dtype=np.float64).reshape(-1)
    if out.shape != (n_coordinates,):
        raise ValueError(
            f"scale must have one entry per coordinate, got {np.shape(scale)} for "
            f"{n_coordinates} coordinates"
        )
    _check_finite("scale", out)
    if np.any(out <= 0.0):
        raise ValueError(f"scale must be > 0 in every coordinate, got min {out.min()}")
    return out


def _warn_small(owner: str, n: int, alpha: float, what: str) -> None:
    warnings.warn(
        f"{owner}: {n} calibration samples are too few for alpha={alpha} "
        f"(rank ceil((n + 1)(1 - alpha)) = {int(conformal_rank(n, alpha))} > n); at least "
        f"{min_calibration_size(alpha)} are needed, so {what} infinite",
        SmallCalibrationSetWarning,
        stacklevel=3,
    )


def _state_value(state: Mapping[str, Any], key: str, kind: str) -> Any:
    if key not in state:
        raise ValueError(f"{kind} state dict is missing the entry {key!r}")
    value = state[key]
    # Checkpoints may hold the arrays as torch tensors (torch.load with
    # weights_only=True refuses numpy arrays); tolist reads those without
    # importing torch, and 0-d arrays from np.load as Python scalars.
    if not isinstance(value, (str, np.ndarray)) and hasattr(value, "tolist"):
        return value.tolist()
    if isinstance(value, np.ndarray) and value.ndim == 0:
        return value.item()
    return value


def _check_kind(state: Mapping[str, Any], kind: str) -> None:
    found = str(_state_value(state, "kind", kind))
    if found != kind:
        raise ValueError(f"state dict has kind {found!r}, expected {kind!r}")


def _state_array(state: Mapping[str, Any], key: str, kind: str) -> np.ndarray:
    return np.array(_state_value(state, key, kind), dtype=np.float64)


def _not_fitted(owner: str, how: str) -> NotFittedError:
    return NotFittedError(f"{owner} is not fitted: call {how} first (or from_state_dict)")


# --------------------------------------------------------------------------- #
# Calibrators
# --------------------------------------------------------------------------- #


@dataclass(eq=False)
class CoordinateCQR:
    """Per-coordinate conformalized quantile regression (Romano, Patterson & Candes 2019).

    Romano, Y., Patterson, E. & Candes, E. "Conformalized Quantile Regression."
    NeurIPS 2019.

    On ``n`` calibration objects and for each coordinate ``d``::

        s_i,d = max(lo_i,d - y_i,d, y_i,d - hi_i,d)
        q_d   = the ceil((n + 1)(1 - alpha))-th smallest of s_1,d .. s_n,d  (+inf if > n)
        C(x)_d = [lo_d - q_d, hi_d + q_d]

    On exchangeable data each coordinate is covered with probability at least
    ``1 - alpha`` and, without ties, at most ``1 - alpha + 1/(n + 1)``. The
    coordinates are covered separately, not jointly (see ``BoxwiseCQR``).

    Fitted attributes: ``q_`` (D,), ``n_calibration_``.
    """

    alpha: float = 0.1
    """Miscoverage per coordinate, in (0, 1)."""

    q_: np.ndarray | None = field(default=None, init=False, repr=False)
    n_calibration_: int = field(default=0, init=False, repr=False)

    kind = "coordinate_cqr"

    def __post_init__(self) -> None:
        self.alpha = _check_alpha(self.alpha)

    def fit(self, lower: np.ndarray, upper: np.ndarray, y: np.ndarray) -> CoordinateCQR:
        """Fit ``q_`` on (n, D) or (n, 8, 3) calibration quantiles and targets."""
        batch = _calibration_batch(lower, upper, y)
        assert batch.y is not None
        n = batch.shape[0]
        self.q_ = conformal_quantile(cqr_scores(batch.lower, batch.upper, batch.y), self.alpha)
        self.n_calibration_ = n
        if int(conformal_rank(n, self.alpha)) > n:
            _warn_small("CoordinateCQR", n, self.alpha, "all bounds are")
        return self

    def apply(self, lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Calibrated ``(lower - q, upper + q)`` in the shape given."""
        if self.q_ is None:
            raise _not_fitted("CoordinateCQR", "fit(lower, upper, y)")
        batch = _batch(lower, upper)
        _check_width(batch, self.q_.size, "CoordinateCQR")
        new_lower, new_upper = conformal_bounds(batch.lower, batch.upper, self.q_)
        return new_lower.reshape(batch.shape), new_upper.reshape(batch.shape)

    def state_dict(self) -> dict[str, Any]:
        if self.q_ is None:
            raise _not_fitted("CoordinateCQR", "fit(lower, upper, y)")
        return {
            "kind": self.kind,
            "alpha": self.alpha,
            "q": self.q_.copy(),
            "n_calibration": self.n_calibration_,
        }

    @classmethod
    def from_state_dict(cls, state: Mapping[str, Any]) -> CoordinateCQR:
        _check_kind(state, cls.kind)
        out = cls(alpha=float(_state_value(state, "alpha", cls.kind)))
        out.q_ = _state_array(state, "q", cls.kind).reshape(-1)
        out.n_calibration_ = int(_state_value(state, "n_calibration", cls.kind))
        return out


@dataclass(eq=False)
class BoxwiseCQR:
    """Simultaneous (box-wise) CQR: all D coordinates covered at once.

    A max-type score over scaled coordinates, as in the conformal prediction
    bands of Diquigiovanni, Fontana & Vantini ("Conformal prediction bands for
    multivariate functional data", J. Multivariate Anal. 2022) applied to the
    CQR scores of Romano et al. (2019)::

        s_i = max_d  max(lo_i,d - y_i,d, y_i,d - hi_i,d) / w_d
        q   = the ceil((n + 1)(1 - alpha))-th smallest of s_1 .. s_n  (+inf if > n)
        C(x) = [lo - q w, hi + q w]   (every coordinate)

    ``s_i <= q`` iff object ``i`` lies inside ``C`` in all coordinates, so on
    exchangeable data the whole box (all 24 corner coordinates) is covered
    with probability at least ``1 - alpha``.

    Scale ``w`` (D,): by default the median over the calibration objects of
    ``hi - lo``, floored at ``scale_floor``, so that a coordinate whose raw
    interval is typically wider gets proportionally more of the correction; the
    median rather than the mean because a few huge raw intervals should not set
    it. Any fixed ``w > 0`` keeps the guarantee; ``w`` depends only on the
    predictions (not on ``y``), and passing ``scale=`` fixed on other data
    (e.g. the training split) makes it exact rather than exact up to the
    ``O(1/n)`` influence of one object on the median.

    Fitted attributes: ``q_`` (float), ``scale_`` (D,), ``n_calibration_``.
    """

    alpha: float = 0.1
    """Miscoverage of the whole box, in (0, 1)."""
    scale_floor: float = 1e-6
    """Lower bound on ``w_d`` in target units (metres), > 0; keeps the score finite."""

    q_: float | None = field(default=None, init=False, repr=False)
    scale_: np.ndarray | None = field(default=None, init=False, repr=False)
    n_calibration_: int = field(default=0, init=False, repr=False)

    kind = "boxwise_cqr"

    def __post_init__(self) -> None:
        self.alpha = _check_alpha(self.alpha)
        self.scale_floor = _check_positive("scale_floor", self.scale_floor)

    def fit(
        self,
        lower: np.ndarray,
        upper: np.ndarray,
        y: np.ndarray,
        scale: np.ndarray | None = None,
    ) -> BoxwiseCQR:
        """Fit ``scale_`` (unless given, (D,) > 0) and ``q_`` on calibration arrays."""
        batch = _calibration_batch(lower, upper, y)
        assert batch.y is not None
        n = batch.shape[0]
        self.scale_ = _calibration_scale(batch, self.scale_floor, scale)
        scores = boxwise_scores(cqr_scores(batch.lower, batch.upper, batch.y), self.scale_)
        self.q_ = float(conformal_quantile(scores, self.alpha))
        self.n_calibration_ = n
        if int(conformal_rank(n, self.alpha)) > n:
            _warn_small("BoxwiseCQR", n, self.alpha, "all bounds are")
        return self

    def apply(self, lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Calibrated ``(lower - q w, upper + q w)`` in the shape given."""
        if self.q_ is None or self.scale_ is None:
            raise _not_fitted("BoxwiseCQR", "fit(lower, upper, y)")
        batch = _batch(lower, upper)
        _check_width(batch, self.scale_.size, "BoxwiseCQR")
        new_lower, new_upper = conformal_bounds(batch.lower, batch.upper, self.q_ * self.scale_)
        return new_lower.reshape(batch.shape), new_upper.reshape(batch.shape)

    def state_dict(self) -> dict[str, Any]:
        if self.q_ is None or self.scale_ is None:
            raise _not_fitted("BoxwiseCQR", "fit(lower, upper, y)")
        return {
            "kind": self.kind,
            "alpha": self.alpha,
            "scale_floor": self.scale_floor,
            "q": self.q_,
            "scale": self.scale_.copy(),
            "n_calibration": self.n_calibration_,
        }

    @classmethod
    def from_state_dict(cls, state: Mapping[str, Any]) -> BoxwiseCQR:
        _check_kind(state, cls.kind)
        out = cls(
            alpha=float(_state_value(state, "alpha", cls.kind)),
            scale_floor=float(_state_value(state, "scale_floor", cls.kind)),
        )
        out.q_ = float(_state_value(state, "q", cls.kind))
        out.scale_ = _state_array(state, "scale", cls.kind).reshape(-1)
        out.n_calibration_ = int(_state_value(state, "n_calibration", cls.kind))
        return out


@dataclass(eq=False)
class NormalizedCQR:
    """Normalised CQR: the score scaled by each object's own raw width.

    The locally adaptive (normalised) conformal score of Papadopoulos et al.
    ("Normalized nonconformity measures for regression conformal prediction",
    2008) and Lei et al. ("Distribution-free predictive inference for
    regression", JASA 2018, Sec. 5.2), on the CQR scores of Romano et al.
    (2019). With ``w_i,d = max(hi_i,d - lo_i,d, scale_floor)`` the object's
    own raw interval width::

        boxwise:     s_i  = max_d  max(lo_i,d - y_i,d, y_i,d - hi_i,d) / w_i,d
                     q    = the ceil((n + 1)(1 - alpha))-th smallest of s_1 .. s_n
                     C(x) = [lo - q w(x), hi + q w(x)]   (every coordinate)
        coordinate:  s_i,d = max(lo_i,d - y_i,d, y_i,d - hi_i,d) / w_i,d
                     q_d  = the same rank of s_1,d .. s_n,d
                     C(x)_d = [lo_d - q_d w_d(x), hi_d + q_d w_d(x)]

    (``+inf`` when the rank exceeds ``n``). ``w`` depends only on the
    prediction, never on ``y``, and ``w > 0``, so ``s_i <= q`` iff object ``i``
    lies in ``C`` (all coordinates, or coordinate ``d``): on exchangeable data
    the coverage is at least ``1 - alpha`` and, without ties, at most
    ``1 - alpha + 1/(n + 1)``, as for ``BoxwiseCQR`` / ``CoordinateCQR``. Unlike
    theirs, the correction grows with the object's raw width: a box the model
    itself is unsure of gets wide bounds, a confident one stays narrow. The
    floor keeps the score finite and gives a confidently wrong box (raw width
    near 0) at least ``q * scale_floor`` of correction.

    Fitted attributes: ``q_`` ((1,) boxwise, (D,) coordinate),
    ``n_coordinates_`` (D), ``n_calibration_``.
    """

    alpha: float = 0.1
    """Miscoverage of the whole box (boxwise) or of each coordinate, in (0, 1)."""
    mode: Literal["coordinate", "boxwise"] = "boxwise"
    """"boxwise" (all coordinates at once, one quantile) or "coordinate"."""
    scale_floor: float = 0.5
    """Lower bound on the per-object width ``w``, in target units (metres), > 0. The
    default was chosen on the detector's validation frames (0.05 to 2 m tried; 0.5 m
    gave the lowest interval score): below it, a coordinate's raw width says little
    about its error, and an unfloored tiny width would leave a wrong box narrow."""

    q_: np.ndarray | None = field(default=None, init=False, repr=False)
    n_coordinates_: int = field(default=0, init=False, repr=False)
    n_calibration_: int = field(default=0, init=False, repr=False)

    kind = "normalized_cqr"

    def __post_init__(self) -> None:
        self.alpha = _check_alpha(self.alpha)
        self.scale_floor = _check_positive("scale_floor", self.scale_floor)
        if self.mode not in ("coordinate", "boxwise"):
            raise ValueError(f"mode must be 'coordinate' or 'boxwise', got {self.mode!r}")

    def width(self, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
        """(n, D) raw bounds -> (n, D) per-object scale ``max(upper - lower, scale_floor)``."""
        return np.maximum(upper - lower, self.scale_floor)

    def scores(self, lower: np.ndarray, upper: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Normalised scores of (n, ...) arrays: (n,) boxwise, (n, D) coordinate."""
        batch = _batch(lower, upper, y)
        assert batch.y is not None
        scaled = cqr_scores(batch.lower, batch.upper, batch.y) / self.width(
            batch.lower, batch.upper
        )
        return np.max(scaled, axis=1) if self.mode == "boxwise" else scaled

    def fit(self, lower: np.ndarray, upper: np.ndarray, y: np.ndarray) -> NormalizedCQR:
        """Fit ``q_`` on (n, D) or (n, 8, 3) calibration quantiles and targets."""
        batch = _calibration_batch(lower, upper, y)
        n = batch.shape[0]
        q = conformal_quantile(self.scores(lower, upper, y), self.alpha)
        self.q_ = np.asarray(q, dtype=np.float64).reshape(-1)
        self.n_coordinates_ = batch.lower.shape[1]
        self.n_calibration_ = n
        if int(conformal_rank(n, self.alpha)) > n:
            _warn_small("NormalizedCQR", n, self.alpha, "all bounds are")
        return self

    def apply(self, lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Calibrated ``(lower - q w, upper + q w)`` with each object's own ``w``, shape given."""
        if self.q_ is None:
            raise _not_fitted("NormalizedCQR", "fit(lower, upper, y)")
        batch = _batch(lower, upper)
        _check_width(batch, self.n_coordinates_, "NormalizedCQR")
        w = self.width(batch.lower, batch.upper)
        q = self.q_[0] if self.mode == "boxwise" else self.q_
        # inf * w stays inf (w > 0): a too-small calibration set gives infinite bounds.
        new_lower, new_upper = conformal_bounds(batch.lower, batch.upper, q * w)
        return new_lower.reshape(batch.shape), new_upper.reshape(batch.shape)

    def state_dict(self) -> dict[str, Any]:
        if self.q_ is None:
            raise _not_fitted("NormalizedCQR", "fit(lower, upper, y)")
        return {
            "kind": self.kind,
            "alpha": self.alpha,
            "mode": self.mode,
            "scale_floor": self.scale_floor,
            "q": self.q_.copy(),
            "n_coordinates": self.n_coordinates_,
            "n_calibration": self.n_calibration_,
        }

    @classmethod
    def from_state_dict(cls, state: Mapping[str, Any]) -> NormalizedCQR:
        _check_kind(state, cls.kind)
        mode = str(_state_value(state, "mode", cls.kind))
        if mode not in ("coordinate", "boxwise"):
            raise ValueError(f"mode must be 'coordinate' or 'boxwise', got {mode!r}")
        out = cls(
            alpha=float(_state_value(state, "alpha", cls.kind)),
            mode="boxwise" if mode == "boxwise" else "coordinate",
            scale_floor=float(_state_value(state, "scale_floor", cls.kind)),
        )
        q = _state_array(state, "q", cls.kind).reshape(-1)
        d = int(_state_value(state, "n_coordinates", cls.kind))
        if q.size != (1 if mode == "boxwise" else d):
            raise ValueError(
                f"NormalizedCQR state has {q.size} quantiles, inconsistent with {d} "
                f"coordinates in {mode} mode"
            )
        out.q_ = q
        out.n_coordinates_ = d
        out.n_calibration_ = int(_state_value(state, "n_calibration", cls.kind))
        return out


@dataclass(eq=False)
class MondrianCQR:
    """NMI-conditional (Mondrian) CQR: the calibration of ``mode`` fitted per NMI bin.

    Mondrian conformal prediction (Vovk, Lindsay, Nouretdinov & Gammerman,
    "Mondrian Confidence Machine", 2003; Vovk, Gammerman & Shafer,
    "Algorithmic Learning in a Random World", 2005, Sec. 4.5): with the objects
    split into categories ``b(x)`` fixed in advance, conformal calibration
    within each category gives coverage conditional on the category. Here
    ``b = bin of clip(nmi, 0, 1)`` for the interior ``bin_edges``
    ``e_1 < ... < e_{B-1}``: bins ``[0, e_1), [e_1, e_2), ..., [e_{B-1}, 1]``.
    For bin ``b`` with ``n_b`` calibration objects::

        coordinate: q_b,d = ceil((n_b + 1)(1 - alpha))-th smallest s_i,d over i in bin b
                    C(x)  = [lo - q_b(x), hi + q_b(x)]
        boxwise:    q_b   = same rank of max_d s_i,d / w_d over i in bin b
                    C(x)  = [lo - q_b(x) w, hi + q_b(x) w]

    with ``w`` the ``BoxwiseCQR`` scale, computed on all calibration objects
    (pooled, so that a sparse bin still has one) unless given. On exchangeable
    data the coverage holds in every bin, and a bin whose objects err more
    (low NMI) gets wider bounds.

    The default edges are fixed, (0.25, 0.5, 0.75): fixed edges are part of the
    configuration and do not depend on the calibration set, which exchangeability
    within a bin needs; ``nmi_bin_edges`` picks equal-count edges from other data.

    A bin with fewer than ``min_calibration_size(alpha)`` calibration objects,
    none included, gets ``q = +inf``: infinite bounds, never a pooled or other
    finite stand-in that would carry no guarantee. ``fit`` warns once naming
    those bins and their counts, and ``apply`` warns again whenever objects
    land in them, since that is when the bounds become infinite.

    Fitted attributes: ``q_`` ((B, D) coordinate, (B,) boxwise), ``scale_``
    ((D,), boxwise only), ``counts_`` (B,) calibration objects per bin.
    """

    alpha: float = 0.1
    """Miscoverage within each bin, in (0, 1)."""
    bin_edges: tuple[float, ...] = (0.25, 0.5, 0.75)
    """Interior NMI edges, strictly increasing inside (0, 1); () gives one bin."""
    mode: Literal["coordinate", "boxwise"] = "coordinate"
    """"coordinate" (each coordinate separately) or "boxwise" (all at once)."""
    scale_floor: float = 1e-6
    """Lower bound on the box-wise scale, > 0 (boxwise mode)."""

    q_: np.ndarray | None = field(default=None, init=False, repr=False)
    scale_: np.ndarray | None = field(default=None, init=False, repr=False)
    counts_: np.ndarray | None = field(default=None, init=False, repr=False)

    kind = "mondrian_cqr"

    def __post_init__(self) -> None:
        self.alpha = _check_alpha(self.alpha)
        self.scale_floor = _check_positive("scale_floor", self.scale_floor)
        if self.mode not in ("coordinate", "boxwise"):
            raise ValueError(f"mode must be 'coordinate' or 'boxwise', got {self.mode!r}")
        edges = np.asarray(self.bin_edges, dtype=np.float64).reshape(-1)
        if not np.all(np.isfinite(edges)) or np.any(edges <= 0.0) or np.any(edges >= 1.0):
            raise ValueError(
                f"bin_edges must lie in the open interval (0, 1), got {self.bin_edges!r}"
            )
        if np.any(np.diff(edges) <= 0.0):
            raise ValueError(f"bin_edges must be strictly increasing, got {self.bin_edges!r}")
        self.bin_edges = tuple(float(e) for e in edges)

    @property
    def n_bins(self) -> int:
        return len(self.bin_edges) + 1

    def bin_index(self, nmi: np.ndarray) -> np.ndarray:
        """(n,) raw NMI -> (n,) int bin of ``clip(nmi, 0, 1)`` in ``0 .. n_bins - 1``."""
        values = np.clip(_finite_vector("nmi", nmi), 0.0, 1.0)
        return np.searchsorted(np.asarray(self.bin_edges), values, side="right")

    def fit(
        self,
        lower: np.ndarray,
        upper: np.ndarray,
        y: np.ndarray,
        nmi: np.ndarray,
        scale: np.ndarray | None = None,
    ) -> MondrianCQR:
        """Fit the per-bin quantiles on calibration arrays and their (n,) raw NMI."""
        if scale is not None and self.mode == "coordinate":
            raise ValueError("scale is only used in mode='boxwise'; got a scale in coordinate mode")
        batch = _calibration_batch(lower, upper, y)
        assert batch.y is not None
        bins = self.bin_index(_check_nmi(nmi, batch.shape[0]))
        scores = cqr_scores(batch.lower, batch.upper, batch.y)
        if self.mode == "boxwise":
            self.scale_ = _calibration_scale(batch, self.scale_floor, scale)
            scores = boxwise_scores(scores, self.scale_)[:, None]
        counts = np.bincount(bins, minlength=self.n_bins)
        q = np.empty((self.n_bins, scores.shape[1]))
        ranks = conformal_rank(counts, self.alpha)
        for b in range(self.n_bins):
            q[b] = _rank_quantile(scores[bins == b], int(ranks[b]))
        self.q_ = q[:, 0] if self.mode == "boxwise" else q
        self.counts_ = counts
        short = np.flatnonzero(ranks > counts)
        if short.size:
            warnings.warn(
                f"MondrianCQR: NMI bins {short.tolist()} hold {counts[short].tolist()} "
                f"calibration samples; alpha={self.alpha} needs at least "
                f"{min_calibration_size(self.alpha)} per bin, so their bounds are infinite",
                SmallCalibrationSetWarning,
                stacklevel=2,
            )
        return self

    def apply(
        self, lower: np.ndarray, upper: np.ndarray, nmi: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Calibrated bounds, each object with the quantile of its NMI bin, in the shape given."""
        if self.q_ is None:
            raise _not_fitted("MondrianCQR", "fit(lower, upper, y, nmi)")
        batch = _batch(lower, upper)
        bins = self.bin_index(_check_nmi(nmi, batch.shape[0]))
        if self.mode == "boxwise":
            assert self.scale_ is not None
            _check_width(batch, self.scale_.size, "MondrianCQR")
            q_obj = self.q_[bins]
            offset = q_obj[:, None] * self.scale_
            infinite = np.isinf(q_obj)
        else:
            _check_width(batch, self.q_.shape[1], "MondrianCQR")
            offset = self.q_[bins]
            infinite = np.any(np.isinf(offset), axis=1)
        if np.any(infinite):
            warnings.warn(
                f"MondrianCQR: objects fell in NMI bins {np.unique(bins[infinite]).tolist()} "
                "whose calibration set was too small for alpha: their bounds are infinite",
                SmallCalibrationSetWarning,
                stacklevel=2,
            )
        new_lower, new_upper = conformal_bounds(batch.lower, batch.upper, offset)
        return new_lower.reshape(batch.shape), new_upper.reshape(batch.shape)

    def state_dict(self) -> dict[str, Any]:
        if self.q_ is None or self.counts_ is None:
            raise _not_fitted("MondrianCQR", "fit(lower, upper, y, nmi)")
        state: dict[str, Any] = {
            "kind": self.kind,
            "alpha": self.alpha,
            "mode": self.mode,
            "scale_floor": self.scale_floor,
            "bin_edges": np.asarray(self.bin_edges, dtype=np.float64),
            "q": self.q_.copy(),
            "counts": self.counts_.copy(),
        }
        if self.scale_ is not None:
            state["scale"] = self.scale_.copy()
        return state

    @classmethod
    def from_state_dict(cls, state: Mapping[str, Any]) -> MondrianCQR:
        _check_kind(state, cls.kind)
        mode = str(_state_value(state, "mode", cls.kind))
        if mode not in ("coordinate", "boxwise"):
            raise ValueError(f"mode must be 'coordinate' or 'boxwise', got {mode!r}")
        edges = _state_array(state, "bin_edges", cls.kind).reshape(-1)
        out = cls(
            alpha=float(_state_value(state, "alpha", cls.kind)),
            bin_edges=tuple(float(e) for e in edges),
            mode="boxwise" if mode == "boxwise" else "coordinate",
            scale_floor=float(_state_value(state, "scale_floor", cls.kind)),
        )
        q = _state_array(state, "q", cls.kind)
        expected_ndim = 1 if mode == "boxwise" else 2
        if q.ndim != expected_ndim or q.shape[0] != out.n_bins:
            raise ValueError(
                f"MondrianCQR state has q of shape {q.shape}, inconsistent with "
                f"{out.n_bins} bins in {mode} mode"
            )
        out.q_ = q
        out.counts_ = np.array(_state_value(state, "counts", cls.kind), dtype=np.int64)
        if mode == "boxwise":
            out.scale_ = _state_array(state, "scale", cls.kind).reshape(-1)
        return out


@dataclass(eq=False)
class AdaptiveConformal:
    """Adaptive conformal inference (Gibbs & Candes 2021) on box-wise CQR scores.

    Gibbs, I. & Candes, E. "Adaptive Conformal Inference Under Distribution
    Shift." NeurIPS 2021. For streams whose conditions drift (weather changing
    inside an episode), where ground truth arrives after each step. With the
    box-wise score ``s = max_d max(lo_d - y_d, y_d - hi_d) / w_d`` of
    ``BoxwiseCQR`` (``w`` fixed at ``fit``; for D = 1 this is plain CQR) and a
    score set ``S`` of size ``m``::

        q_t  = the ceil((m + 1)(1 - alpha_t))-th smallest of S
               (+inf if > m, i.e. alpha_t < 1/(m + 1) and always for alpha_t <= 0;
                -inf if < 1, i.e. alpha_t >= 1: the zero-width interval at the raw midpoint)
        C_t  = [lo - q_t w, hi + q_t w]
        err_t = fraction of step t's objects not inside C_t in every coordinate
        alpha_{t+1} = alpha_t + gamma (alpha - err_t)

    For ``alpha_t >= 1`` the theory's empty set is returned as a zero-width
    interval rather than the raw one: it errs with probability one, which is
    what keeps ``alpha_t <= 1 + gamma`` and hence, for every sequence, the
    long-run error bound ``aci_error_bound`` (Prop. 4.1); the raw interval
    might cover and let ``alpha_t`` grow without limit.

    Updates are per step, not per object: all objects of a frame are
    predicted with the same ``alpha_t``, so ``err_t`` is their error fraction
    and ``gamma`` keeps its per-step meaning whatever the number of objects; a
    step with no objects leaves ``alpha_t`` unchanged. ``error_rate`` is
    the mean of ``err_t`` over the steps so far, the quantity the bound is
    about.

    ``S`` is the calibration scores from ``fit``; with ``window > 0`` the
    scores ``observe`` sees are appended and only the last ``window`` kept, as
    Gibbs & Candes do with their recent-data calibration sets.
    """

    alpha: float = 0.1
    """Target long-run miscoverage of a box, in (0, 1)."""
    gamma: float = 0.005
    """Step size of the alpha_t update, > 0."""
    window: int = 0
    """0: keep the calibration scores; > 0: a running window of that many latest scores."""
    scale_floor: float = 1e-6
    """Lower bound on the box-wise scale, > 0."""

    scores_: np.ndarray | None = field(default=None, init=False, repr=False)
    scale_: np.ndarray | None = field(default=None, init=False, repr=False)
    alpha_t_: float = field(default=float("nan"), init=False, repr=False)
    n_steps_: int = field(default=0, init=False, repr=False)
    sum_errors_: float = field(default=0.0, init=False, repr=False)

    kind = "adaptive_conformal"

    def __post_init__(self) -> None:
        self.alpha = _check_alpha(self.alpha)
        self.gamma = _check_positive("gamma", self.gamma)
        self.scale_floor = _check_positive("scale_floor", self.scale_floor)
        if isinstance(self.window, bool) or not isinstance(self.window, (int, np.integer)):
            raise ValueError(f"window must be an int >= 0, got {self.window!r}")
        if self.window < 0:
            raise ValueError(
                f"window must be >= 0 (0 keeps the calibration set), got {self.window}"
            )
        self.window = int(self.window)

    @property
    def alpha_t(self) -> float:
        """Current working miscoverage ``alpha_t`` (may leave [0, 1] by at most gamma)."""
        self._require_fitted()
        return self.alpha_t_

    @property
    def n_steps(self) -> int:
        return self.n_steps_

    @property
    def error_rate(self) -> float:
        """Mean of ``err_t`` over the steps so far (NaN before the first step)."""
        return self.sum_errors_ / self.n_steps_ if self.n_steps_ else float("nan")

    def _require_fitted(self) -> tuple[np.ndarray, np.ndarray]:
        if self.scores_ is None or self.scale_ is None:
            raise _not_fitted("AdaptiveConformal", "fit(lower, upper, y)")
        return self.scores_, self.scale_

    def fit(
        self,
        lower: np.ndarray,
        upper: np.ndarray,
        y: np.ndarray,
        scale: np.ndarray | None = None,
    ) -> AdaptiveConformal:
        """Set the base scores and scale from calibration arrays; reset ``alpha_t = alpha``."""
        batch = _calibration_batch(lower, upper, y)
        assert batch.y is not None
        self.scale_ = _calibration_scale(batch, self.scale_floor, scale)
        scores = boxwise_scores(cqr_scores(batch.lower, batch.upper, batch.y), self.scale_)
        self.scores_ = scores[-self.window :] if self.window else scores
        self.alpha_t_ = self.alpha
        self.n_steps_ = 0
        self.sum_errors_ = 0.0
        m = self.scores_.size
        if int(conformal_rank(m, self.alpha)) > m:
            _warn_small("AdaptiveConformal", m, self.alpha, "the initial bounds are")
        return self

    def quantile(self) -> float:
        """Current ``q_t`` (in units of the scale ``w``), +inf / -inf at the ends."""
        scores, _ = self._require_fitted()
        k = int(conformal_rank(scores.size, self.alpha_t_))
        return float(_rank_quantile(scores, k))

    def interval(self, lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``C_t`` for this step's objects, ``(lower - q_t w, upper + q_t w)``, shape given."""
        _, scale = self._require_fitted()
        batch = _batch(lower, upper)
        _check_width(batch, scale.size, "AdaptiveConformal")
        new_lower, new_upper = conformal_bounds(batch.lower, batch.upper, self.quantile() * scale)
        return new_lower.reshape(batch.shape), new_upper.reshape(batch.shape)

    def restart_from(self, fitted: AdaptiveConformal) -> AdaptiveConformal:
        """Take ``fitted``'s calibration scores and scale, and restart the stream here.

        Keeps this object's own ``alpha`` and ``gamma``; the working miscoverage
        ``alpha_t`` starts again at ``alpha``. Returns ``self``. This is how an
        episode starts from the checkpoint's stored state.
        """
        if not np.isfinite(fitted.alpha_t_):
            raise _not_fitted("AdaptiveConformal", "fit")
        self.scale_, self.scores_ = fitted.scale_, fitted.scores_
        self.alpha_t_ = self.alpha
        return self

    def update(self, covered: bool | np.ndarray) -> float:
        """One step: ``alpha_t += gamma (alpha - err_t)`` with ``err_t`` = uncovered fraction.

        ``covered``: a bool or (k,) bools, one per object of the step (each
        object covered in all coordinates). Returns the new ``alpha_t``.
        """
        self._require_fitted()
        flags = np.asarray(covered).reshape(-1)
        if flags.dtype != np.bool_:
            if not np.all((flags == 0) | (flags == 1)):
                raise ValueError(f"covered must be bools (or 0/1), got {flags}")
            flags = flags.astype(bool)
        if flags.size == 0:
            return self.alpha_t_
        err = 1.0 - float(np.mean(flags))
        self.alpha_t_ += self.gamma * (self.alpha - err)
        self.n_steps_ += 1
        self.sum_errors_ += err
        return self.alpha_t_

    def observe(self, lower: np.ndarray, upper: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Score one step with ground truth: (k,) coverage of ``C_t``; updates ``alpha_t``.

        With ``window > 0`` the step's scores also enter the running window.
        """
        _, scale = self._require_fitted()
        batch = _batch(lower, upper, y)
        assert batch.y is not None
        _check_width(batch, scale.size, "AdaptiveConformal")
        new_lower, new_upper = conformal_bounds(batch.lower, batch.upper, self.quantile() * scale)
        covered = np.all((batch.y >= new_lower) & (batch.y <= new_upper), axis=1)
        self.update(covered)
        if self.window and batch.shape[0]:
            step_scores = boxwise_scores(cqr_scores(batch.lower, batch.upper, batch.y), scale)
            assert self.scores_ is not None
            self.scores_ = np.concatenate([self.scores_, step_scores])[-self.window :]
        return covered

    def state_dict(self) -> dict[str, Any]:
        scores, scale = self._require_fitted()
        return {
            "kind": self.kind,
            "alpha": self.alpha,
            "gamma": self.gamma,
            "window": self.window,
            "scale_floor": self.scale_floor,
            "scores": scores.copy(),
            "scale": scale.copy(),
            "alpha_t": self.alpha_t_,
            "n_steps": self.n_steps_,
            "sum_errors": self.sum_errors_,
        }

    @classmethod
    def from_state_dict(cls, state: Mapping[str, Any]) -> AdaptiveConformal:
        _check_kind(state, cls.kind)
        out = cls(
            alpha=float(_state_value(state, "alpha", cls.kind)),
            gamma=float(_state_value(state, "gamma", cls.kind)),
            window=int(_state_value(state, "window", cls.kind)),
            scale_floor=float(_state_value(state, "scale_floor", cls.kind)),
        )
        out.scores_ = _state_array(state, "scores", cls.kind).reshape(-1)
        out.scale_ = _state_array(state, "scale", cls.kind).reshape(-1)
        out.alpha_t_ = float(_state_value(state, "alpha_t", cls.kind))
        out.n_steps_ = int(_state_value(state, "n_steps", cls.kind))
        out.sum_errors_ = float(_state_value(state, "sum_errors", cls.kind))
        return out


Calibrator = CoordinateCQR | BoxwiseCQR | NormalizedCQR | MondrianCQR | AdaptiveConformal

_KINDS: dict[str, type[Calibrator]] = {
    CoordinateCQR.kind: CoordinateCQR,
    BoxwiseCQR.kind: BoxwiseCQR,
    NormalizedCQR.kind: NormalizedCQR,
    MondrianCQR.kind: MondrianCQR,
    AdaptiveConformal.kind: AdaptiveConformal,
}


def load_calibrator(state: Mapping[str, Any]) -> Calibrator:
    """Rebuild a fitted calibrator from its ``state_dict()``, dispatching on ``state["kind"]``.

    Also accepts the dict read back from ``np.load`` of an ``np.savez`` file,
    whose scalars and strings are 0-d arrays.
    """
    if "kind" not in state:
        raise ValueError(f"state dict has no 'kind' entry; known kinds: {sorted(_KINDS)}")
    kind = str(_state_value(state, "kind", "calibrator"))
    if kind not in _KINDS:
        raise ValueError(f"unknown calibrator kind {kind!r}; known kinds: {sorted(_KINDS)}")
    return _KINDS[kind].from_state_dict(state)
