"""Does one perception crash less than another *at the same speed*? Over training runs.

A policy that drives slower crashes less whatever it sees, so a lower
collision rate alone does not show that a perception helps (docs/agents.md).
Each training run is one point: its mean speed ``v`` and its crashes in its
evaluation episodes. The model is a binomial logistic regression over runs,

    logit P(an episode of run r crashes) = b0 + b1 (v_r - v_ref) + b2 [r sees perception A],

one speed slope for both perceptions and an offset ``b2``: ``exp(b2)`` is A's
odds of a crash relative to B's at equal mean speed. Three tests of ``b2 = 0``:

- the likelihood-ratio test, which takes every episode as independent and so
  trusts 150 episodes of one run as much as 150 runs;
- the same test with its statistic divided by the runs' Pearson dispersion
  (quasi-binomial), which widens it by how far the runs spread beyond binomial noise;
- an exact sign-flip test over paired runs (A and B trained with the same seed
  and constraint): under the null, swapping the two labels within a pair is as
  likely as not, so it needs no assumption that runs of one perception share a
  crash rate at a given speed (the seed-to-seed spread is large).

``exp(b2)`` gets three 95 % intervals: Wald's, the profile likelihood's, and the
profile widened by the dispersion (quasi-binomial). When one perception's runs never
crash the fit is separated (``b2`` is infinite) and only the profile intervals say
anything: finite on the side the data inform.
"""

from __future__ import annotations

import csv
import itertools
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np

MAX_EXACT_PAIRS = 16
"""Up to this many pairs the sign-flip test enumerates all 2^pairs relabellings."""


@dataclass(frozen=True)
class TradeoffRun:
    """One training run's evaluation, pooled over its episodes."""

    perception: str
    limit: str
    """The cost limit it was trained under, as written (``"0.1"``), or ``"none"``."""
    seed: int
    """Training seed."""
    episodes: int
    crashes: int
    mean_speed_mps: float
    mean_return: float
    source: str
    """Where the figures come from (an evaluation JSON, or a table in docs/)."""

    def __post_init__(self) -> None:
        if not self.perception:
            raise ValueError("perception must be a non-empty name, got ''")
        if self.limit != "none" and not _is_limit(self.limit):
            raise ValueError(f"limit must be a cost limit >= 0 or 'none', got {self.limit!r}")
        if self.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {self.episodes}")
        if not 0 <= self.crashes <= self.episodes:
            raise ValueError(
                f"crashes must be in [0, episodes={self.episodes}], got {self.crashes}"
            )
        if not math.isfinite(self.mean_speed_mps) or self.mean_speed_mps < 0:
            raise ValueError(f"mean_speed_mps must be finite and >= 0, got {self.mean_speed_mps}")

    @property
    def key(self) -> tuple[str, str, int]:
        return self.perception, self.limit, self.seed


def _is_limit(text: str) -> bool:
    try:
        return math.isfinite(float(text)) and float(text) >= 0
    except ValueError:
        return False


_COLUMNS = tuple(f.name for f in fields(TradeoffRun))
_TYPES = {
    "seed": int,
    "episodes": int,
    "crashes": int,
    "mean_speed_mps": float,
    "mean_return": float,
}


def read_runs(path: Path) -> list[TradeoffRun]:
    """The runs of a CSV written by ``write_runs`` (header: the fields of ``TradeoffRun``)."""
    if not path.is_file():
        raise FileNotFoundError(f"run table {path} does not exist")
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        if tuple(reader.fieldnames or ()) != _COLUMNS:
            raise ValueError(
                f"{path}: header must be {','.join(_COLUMNS)}, got {reader.fieldnames}"
            )
        runs = []
        for line, row in enumerate(reader, start=2):
            try:
                runs.append(TradeoffRun(**{k: _TYPES.get(k, str)(v) for k, v in row.items()}))  # type: ignore[arg-type]
            except ValueError as error:
                raise ValueError(f"{path}, line {line}: {error}") from error
    check_unique(runs)
    return runs


def write_runs(runs: Sequence[TradeoffRun], path: Path) -> None:
    """Write ``runs`` as CSV, replacing ``path`` only once the new file is complete."""
    check_unique(runs)
    partial = path.with_name(path.name + ".partial")
    with partial.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=_COLUMNS, lineterminator="\n")
        writer.writeheader()
        for run in runs:
            writer.writerow(asdict(run))
    partial.replace(path)


def check_unique(runs: Sequence[TradeoffRun]) -> None:
    """ValueError if two runs share perception, limit and seed (one would be counted twice)."""
    seen: set[tuple[str, str, int]] = set()
    for run in runs:
        if run.key in seen:
            raise ValueError(f"two runs with perception, limit, seed = {run.key}")
        seen.add(run.key)


# --- the logistic regression ----------------------------------------------------


@dataclass(frozen=True)
class LogisticFit:
    """A binomial logistic regression's maximum-likelihood fit."""

    coef: np.ndarray
    """(n_coef,) on the logit scale."""
    covariance: np.ndarray
    """(n_coef, n_coef): the inverse Fisher information at ``coef`` (inf where it is singular)."""
    log_likelihood: float
    """In nats, without the binomial coefficients (they cancel in likelihood ratios)."""


def _sigmoid(eta: np.ndarray) -> np.ndarray:
    # exp(-softplus(-eta)): no overflow warning for a separated fit's large |eta|.
    return np.exp(-np.logaddexp(0.0, -eta))


def _log_likelihood(eta: np.ndarray, crashes: np.ndarray, episodes: np.ndarray) -> float:
    return float(np.sum(crashes * eta - episodes * np.logaddexp(0.0, eta)))


def fit_logistic(
    design: np.ndarray,
    crashes: np.ndarray,
    episodes: np.ndarray,
    max_iter: int = 200,
    tol: float = 1e-10,
    offset: np.ndarray | None = None,
    start: np.ndarray | None = None,
) -> LogisticFit:
    """Maximum-likelihood ``logit p = offset + design @ coef``, ``crashes ~ Binomial(episodes, p)``.

    ``design`` (n, n_coef); ``crashes``, ``episodes`` and ``offset`` (n,; default 0),
    the offset a fixed part of the linear predictor; ``start`` (n_coef,) the first
    iterate (default 0; a nearby fit's keeps Newton in range under a large offset). Newton's method
    with step halving, so the log-likelihood never falls. Where the data are
    separated (e.g. a group with no crash) the maximum lies at infinity: the
    iterations then stop once a step gains less than ``tol``, with a large
    coefficient, a log-likelihood close to its supremum, and a huge variance.
    """
    x = np.asarray(design, dtype=np.float64)
    k = np.asarray(crashes, dtype=np.float64)
    n = np.asarray(episodes, dtype=np.float64)
    if x.ndim != 2 or k.shape != (x.shape[0],) or n.shape != k.shape:
        raise ValueError(
            f"design must be (n, p) and counts (n,), got {x.shape}, {k.shape}, {n.shape}"
        )
    if np.any(n < 1) or np.any(k < 0) or np.any(k > n):
        raise ValueError("counts must satisfy 0 <= crashes <= episodes, episodes >= 1")
    o = np.zeros_like(k) if offset is None else np.asarray(offset, dtype=np.float64)
    if o.shape != k.shape:
        raise ValueError(f"offset must be (n,) like the counts, got {o.shape}")
    beta = np.zeros(x.shape[1]) if start is None else np.array(start, dtype=np.float64)
    ll = _log_likelihood(o + x @ beta, k, n)
    for _ in range(max_iter):
        p = _sigmoid(o + x @ beta)
        gradient = x.T @ (k - n * p)
        information = x.T @ ((n * p * (1.0 - p))[:, None] * x)
        step = np.linalg.lstsq(information, gradient, rcond=None)[0]
        t = 1.0
        while t > 1e-10:
            candidate = beta + t * step
            ll_new = _log_likelihood(o + x @ candidate, k, n)
            if ll_new >= ll - 1e-12:
                break
            t *= 0.5
        else:
            break
        beta, gain, ll = candidate, ll_new - ll, ll_new
        if gain < tol:
            break
    p = _sigmoid(o + x @ beta)
    information = x.T @ ((n * p * (1.0 - p))[:, None] * x)
    try:
        covariance = np.linalg.inv(information)
    except np.linalg.LinAlgError:
        covariance = np.full_like(information, np.inf)
    return LogisticFit(coef=beta, covariance=covariance, log_likelihood=ll)


def chi2_1_sf(statistic: float) -> float:
    """P(X >= statistic) for a chi-squared variable with one degree of freedom."""
    return math.erfc(math.sqrt(max(statistic, 0.0) / 2.0))


CHI2_1_95 = 1.959963984540054**2
"""The 0.95 quantile of a chi-squared variable with one degree of freedom."""


def profile_interval(
    design: np.ndarray,
    crashes: np.ndarray,
    episodes: np.ndarray,
    column: int,
    fit: LogisticFit,
    threshold: float = CHI2_1_95,
    span: float = 30.0,
    step: float = 0.25,
) -> tuple[float, float]:
    """Profile-likelihood interval of ``coef[column]``: the values ``c`` whose deviance
    ``2 (fit.log_likelihood - max ll with coef[column] = c)`` is at most ``threshold``.

    Walked out from the estimate in steps of ``step`` (log odds), each edge refined by
    bisection; an interval that reaches ``span`` from 0 is open there (+-inf). Unlike
    the Wald interval it stays finite on the side the data inform when a group never
    crashed (a separated fit, whose maximum lies at infinity and which ``fit``
    approaches). ``threshold``: ``CHI2_1_95`` for 95 %, times the dispersion for the
    quasi-binomial. Returns (-inf, inf) if no value of the span is inside.
    """
    x = np.asarray(design, dtype=np.float64)
    rest = [c for c in range(x.shape[1]) if c != column]
    warm: dict[float, np.ndarray] = {float(fit.coef[column]): np.asarray(fit.coef)[rest]}

    def inside(value: float) -> bool:
        # Newton started from 0 can leave the range of a large offset (predicted rates of
        # exactly 0 or 1), and one started from a separated fit can stall there: both
        # starts are tried (the nearest value's fit as the second), the better kept.
        near = min(warm, key=lambda c: abs(c - value))
        offset = value * x[:, column]
        sub = max(
            (
                fit_logistic(x[:, rest], crashes, episodes, offset=offset, start=begin)
                for begin in (None, warm[near])
            ),
            key=lambda f: f.log_likelihood,
        )
        warm[value] = sub.coef
        # The full fit of a separated model only approaches its supremum: never below 0.
        best = max(fit.log_likelihood, sub.log_likelihood)
        return 2.0 * (best - sub.log_likelihood) <= threshold

    # The deviance is convex in c, so the values inside form one interval around the
    # estimate (clipped to the span: a separated fit's estimate runs off to infinity).
    start = min(max(float(fit.coef[column]), -span), span)
    if not inside(start):
        grid = [float(c) for c in np.arange(-span, span + step / 2, step)]
        hits = [c for c in grid if inside(c)]
        if not hits:
            return -math.inf, math.inf
        start = hits[0]

    def edge(good: float, bad: float) -> float:
        for _ in range(40):
            middle = 0.5 * (good + bad)
            good, bad = (middle, bad) if inside(middle) else (good, middle)
        return 0.5 * (good + bad)

    ends = []
    for direction in (-1.0, 1.0):
        good = start
        while True:
            candidate = good + direction * step
            if abs(candidate) > span:
                ends.append(direction * math.inf)
                break
            if not inside(candidate):
                ends.append(edge(good, candidate))
                break
            good = candidate
    return ends[0], ends[1]


def _exp(x: float) -> float:
    """exp with +-inf kept and overflow as inf."""
    try:
        return math.exp(x)
    except OverflowError:
        return math.inf


# --- the trade-off ----------------------------------------------------------------


@dataclass(frozen=True)
class TradeoffResult:
    """``b2``, A's offset on B at equal speed, with its tests (see the module docstring)."""

    a: str
    b: str
    reference_speed_mps: float
    coef: tuple[float, float, float]
    """(b0, b1 per m/s, b2)."""
    se: tuple[float, float, float]
    odds_ratio: float
    """exp(b2); inf (or 0) when only A's (or only B's) runs crashed, NaN when none did."""
    odds_ratio_ci: tuple[float, float]
    """Wald 95 % interval of exp(b2) ((0, inf) where the fit is separated)."""
    odds_ratio_profile_ci: tuple[float, float]
    """Profile-likelihood 95 % interval of exp(b2) (:func:`profile_interval`): finite on the
    side the data inform when the fit is separated."""
    odds_ratio_quasi_ci: tuple[float, float]
    """The same with the deviance divided by ``dispersion`` (quasi-binomial), wider by it."""
    separated: str
    """``""``, or which perceptions' runs have no crash at all (the MLE of b2 is infinite)."""
    lr_statistic: float
    lr_p: float
    dispersion: float
    """Pearson chi2 / (runs - 3), at least 1: how much more the runs spread than binomial."""
    quasi_p: float
    """The likelihood-ratio test with the statistic divided by ``dispersion`` (quasi-binomial)."""
    pairs: int
    sign_flip_p: float
    """NaN without pairs."""
    sign_flip_exact: bool

    def crash_rate(self, perception: str, speed_mps: float) -> float:
        """The fitted probability that an episode crashes, for ``perception`` at ``speed_mps``."""
        if perception not in (self.a, self.b):
            raise ValueError(f"perception must be {self.a!r} or {self.b!r}, got {perception!r}")
        b0, b1, b2 = self.coef
        eta = (
            b0 + b1 * (speed_mps - self.reference_speed_mps) + (b2 if perception == self.a else 0.0)
        )
        return float(_sigmoid(np.asarray(eta)))


def _design(speeds: np.ndarray, is_a: np.ndarray, reference: float) -> np.ndarray:
    return np.column_stack([np.ones_like(speeds), speeds - reference, is_a.astype(np.float64)])


def _lr_statistic(fit: LogisticFit, null_ll: float) -> float:
    return max(0.0, 2.0 * (fit.log_likelihood - null_ll))


def fit_tradeoff(
    runs: Sequence[TradeoffRun],
    a: str = "mcff",
    b: str = "blind",
    rng: np.random.Generator | None = None,
    flips: int = 4096,
) -> TradeoffResult:
    """Fit the module's model to the runs of perceptions ``a`` and ``b``.

    Runs of other perceptions are left out. Pairs are an ``a`` and a ``b`` run
    with the same limit and seed. With more than ``MAX_EXACT_PAIRS`` pairs the
    sign-flip test draws ``flips`` random relabellings from ``rng`` (required then),
    with p = (hits + 1) / (flips + 1).
    """
    if a == b:
        raise ValueError(f"a and b must be two perceptions, got {a!r} twice")
    chosen = [run for run in runs if run.perception in (a, b)]
    check_unique(chosen)
    for side in (a, b):
        if not any(run.perception == side for run in chosen):
            raise ValueError(f"no run of perception {side!r}")
    speeds = np.array([run.mean_speed_mps for run in chosen])
    k = np.array([run.crashes for run in chosen], dtype=np.float64)
    n = np.array([run.episodes for run in chosen], dtype=np.float64)
    is_a = np.array([run.perception == a for run in chosen])
    reference = float(speeds.mean())
    design = _design(speeds, is_a, reference)
    null = fit_logistic(design[:, :2], k, n)
    full = fit_logistic(design, k, n)
    lr = _lr_statistic(full, null.log_likelihood)

    index = {run.key: i for i, run in enumerate(chosen)}
    pairs = [
        (i, index[(b, run.limit, run.seed)])
        for i, run in enumerate(chosen)
        if run.perception == a and (b, run.limit, run.seed) in index
    ]
    if pairs:
        exact = len(pairs) <= MAX_EXACT_PAIRS
        if exact:
            patterns: Sequence[Sequence[bool]] = list(
                itertools.product((False, True), repeat=len(pairs))
            )
        elif rng is None:
            raise ValueError(
                f"{len(pairs)} pairs > {MAX_EXACT_PAIRS}: pass rng for a random sign-flip test"
            )
        else:
            patterns = (rng.random((flips, len(pairs))) < 0.5).tolist()
        at_least = 0
        for pattern in patterns:
            labels = is_a.copy()
            for swap, (i, j) in zip(pattern, pairs, strict=True):
                if swap:
                    labels[i], labels[j] = labels[j], labels[i]
            # The null model has no label, so its likelihood is the same for every relabelling.
            relabelled = fit_logistic(_design(speeds, labels, reference), k, n)
            at_least += _lr_statistic(relabelled, null.log_likelihood) >= lr - 1e-9
        # A random test counts the observed labelling once more, so p is never 0.
        sign_flip_p = at_least / len(patterns) if exact else (at_least + 1) / (len(patterns) + 1)
    else:
        exact, sign_flip_p = True, math.nan

    # Runs of one perception at one speed differ by more than binomial noise (the seed-to-seed
    # spread); the Pearson statistic measures by how much, and the quasi-binomial test widens by it.
    fitted = _sigmoid(design @ full.coef)
    pearson = float(np.sum((k - n * fitted) ** 2 / (n * fitted * (1.0 - fitted))))
    dispersion = max(1.0, pearson / (len(chosen) - 3)) if len(chosen) > 3 else math.inf
    se = np.sqrt(np.clip(np.diag(full.covariance), 0.0, np.inf))
    b2, se2 = float(full.coef[2]), float(se[2])
    # Newton stops a separated fit at a large b2 with a huge variance: its point and
    # Wald interval say nothing, the profile likelihood still bounds one side.
    no_crash = [side for side in (a, b) if not k[is_a == (side == a)].any()]
    separated = " and ".join(no_crash)
    if separated:
        odds_ratio = math.nan if len(no_crash) == 2 else (0.0 if no_crash == [a] else math.inf)
        low, high = 0.0, math.inf
    else:
        odds_ratio = _exp(b2)
        low, high = (
            (_exp(b2 - 1.96 * se2), _exp(b2 + 1.96 * se2))
            if math.isfinite(se2)
            else (0.0, math.inf)
        )

    def odds_interval(threshold: float) -> tuple[float, float]:
        if len(no_crash) == 2 or not math.isfinite(threshold):
            return 0.0, math.inf
        low_b2, high_b2 = profile_interval(design, k, n, 2, full, threshold=threshold)
        return _exp(low_b2), _exp(high_b2)

    profile, quasi = odds_interval(CHI2_1_95), odds_interval(CHI2_1_95 * dispersion)
    return TradeoffResult(
        a=a,
        b=b,
        reference_speed_mps=reference,
        coef=(float(full.coef[0]), float(full.coef[1]), b2),
        se=(float(se[0]), float(se[1]), se2),
        odds_ratio=odds_ratio,
        odds_ratio_ci=(low, high),
        odds_ratio_profile_ci=profile,
        odds_ratio_quasi_ci=quasi,
        separated=separated,
        lr_statistic=lr,
        lr_p=chi2_1_sf(lr),
        dispersion=dispersion,
        quasi_p=chi2_1_sf(lr / dispersion),
        pairs=len(pairs),
        sign_flip_p=sign_flip_p,
        sign_flip_exact=exact,
    )


def speed_bands(
    runs: Sequence[TradeoffRun], edges: Sequence[float], perceptions: Sequence[str]
) -> list[dict[str, tuple[int, int, int]]]:
    """Per band ``[edges[i], edges[i+1])`` of run mean speed (m/s): perception -> counts.

    The counts are (runs, crashes, episodes).
    The first band starts at 0 and the last ends at infinity, so every run falls in one.
    """
    bounds = [0.0, *edges, math.inf]
    if any(low >= high for low, high in itertools.pairwise(bounds)):
        raise ValueError(f"edges must be increasing and > 0, got {list(edges)}")
    bands = []
    for low, high in itertools.pairwise(bounds):
        band = {}
        for perception in perceptions:
            inside = [
                r for r in runs if r.perception == perception and low <= r.mean_speed_mps < high
            ]
            band[perception] = (
                len(inside),
                sum(r.crashes for r in inside),
                sum(r.episodes for r in inside),
            )
        bands.append(band)
    return bands
