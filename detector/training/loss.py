"""The paper's training loss (eqs. 5-8) as restated by docs/design.md §3.

::

    L = SmoothL1(y, y_hat) (1 + 0.01 U) + KL + INTSCORE + COMCAL

- ``U``: batch mean of ``Q_h - Q_l`` over all coordinates, detached.
- ``KL = 0.5 (tr V + mu^T mu - d - ln|V|)`` of the fused latent against
  ``N(0, I)``, batch mean.
- ``INTSCORE`` (eq. 7, Gneiting & Raftery 2007) with ``alpha = 1 - p``::

      (Q_h - Q_l) + (2/alpha)(Q_l - y) 1{y < Q_l} + (2/alpha)(y - Q_h) 1{y > Q_h}

- ``COMCAL = (1 - NMI) CAL + NMI SHARP`` with NMI the clipped batch mean of the
  fusion's NMI, detached (or a fixed value for the fixed-balance ablation);
  ``SHARP = mean(Q_h - Q_l)``.
- ``CAL`` (``cal="chung"``, the default): Chung et al. 2021's combined
  calibration loss on each bound with its own level: for bound ``Q`` at level
  ``tau`` with running fraction ``f`` of ``y <= Q``, add ``mean((y - Q)
  1{y > Q})`` if ``f < tau`` (push up), else ``mean((Q - y) 1{y < Q})`` (push
  down). ``cal="paper"``: eq. 8b literally, both bounds pushed up if the
  running interval coverage is below ``p``, both pushed down if above (nothing
  at equality), which moves ``Q_l`` the wrong way when coverage is low.

Means are over the 24 coordinates of each box and the batch. The running
fractions (the paper's ``p_cov_avg``) are the mean of the batch fractions over
the epoch's batches so far, held by an explicit :class:`CoverageTracker`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor

from detector.errors import ConfigError
from detector.model.fusion import FusionOutput, logdet_from_chol


@dataclass(frozen=True)
class LossConfig:
    """Weights and levels of the MCFF loss."""

    p: float = 0.9
    """Target interval coverage, in (0.5, 1); ``alpha = 1 - p`` in the interval score."""
    tau_l: float = 0.05
    """Level of the lower quantile ``Q_l``, in (0, tau_h)."""
    tau_h: float = 0.95
    """Level of the upper quantile ``Q_h``, in (tau_l, 1)."""
    u_weight: float = 0.01
    """Weight of the detached mean width ``U`` on SmoothL1, ``(1 + u_weight U)``, >= 0."""
    kl_weight: float = 1.0
    """Weight of the KL term, >= 0 (1 in the paper)."""
    smooth_l1_beta_m: float = 1.0
    """SmoothL1's quadratic-to-linear switch, metres, > 0 (PyTorch's default 1)."""
    cal: Literal["chung", "paper"] = "chung"
    """CAL form: ``"chung"`` (docs/design.md §3) or ``"paper"`` (eq. 8b literally; ablation)."""
    nmi_override: float | None = None
    """Fixed COMCAL balance in [0, 1] (the fixed-NMI ablation); None uses the batch NMI."""

    def __post_init__(self) -> None:
        if not 0.5 < self.p < 1.0:
            raise ConfigError(f"LossConfig.p must lie in (0.5, 1), got {self.p}")
        if not 0.0 < self.tau_l < self.tau_h < 1.0:
            raise ConfigError(
                "LossConfig.tau_l and tau_h must satisfy 0 < tau_l < tau_h < 1, "
                f"got tau_l={self.tau_l}, tau_h={self.tau_h}"
            )
        if self.u_weight < 0:
            raise ConfigError(f"LossConfig.u_weight must be >= 0, got {self.u_weight}")
        if self.kl_weight < 0:
            raise ConfigError(f"LossConfig.kl_weight must be >= 0, got {self.kl_weight}")
        if self.smooth_l1_beta_m <= 0:
            raise ConfigError(
                f"LossConfig.smooth_l1_beta_m must be > 0, got {self.smooth_l1_beta_m}"
            )
        if self.cal not in ("chung", "paper"):
            raise ConfigError(f"LossConfig.cal must be 'chung' or 'paper', got {self.cal!r}")
        if self.nmi_override is not None and not 0.0 <= self.nmi_override <= 1.0:
            raise ConfigError(
                f"LossConfig.nmi_override must be None or lie in [0, 1], got {self.nmi_override}"
            )

    @property
    def alpha(self) -> float:
        return 1.0 - self.p


class CoverageFractions(NamedTuple):
    """Fractions over coordinates: ``lo`` of ``y <= Q_l`` (target tau_l), ``hi``
    of ``y <= Q_h`` (target tau_h), ``interval`` of ``Q_l <= y <= Q_h`` (target p)."""

    lo: float
    hi: float
    interval: float


def coverage_fractions(y: Tensor, q_lo: Tensor, q_hi: Tensor) -> CoverageFractions:
    """The batch's :class:`CoverageFractions` (python floats, no gradient)."""
    with torch.no_grad():
        below_lo = (y <= q_lo).double().mean()
        below_hi = (y <= q_hi).double().mean()
        inside = ((q_lo <= y) & (y <= q_hi)).double().mean()
    return CoverageFractions(float(below_lo), float(below_hi), float(inside))


class CoverageTracker:
    """Running coverage fractions over an epoch's batches (the paper's ``p_cov_avg``).

    Each batch counts once, whatever its size: the fractions are the mean of
    the batch fractions. Call :meth:`reset` at the start of every epoch.
    """

    def __init__(self) -> None:
        self._sums = [0.0, 0.0, 0.0]
        self._batches = 0

    def reset(self) -> None:
        self._sums = [0.0, 0.0, 0.0]
        self._batches = 0

    @property
    def num_batches(self) -> int:
        return self._batches

    def update(self, batch: CoverageFractions) -> CoverageFractions:
        """Add one batch's fractions; return the running means including it."""
        self._sums = [s + v for s, v in zip(self._sums, batch, strict=True)]
        self._batches += 1
        return self.mean()

    def mean(self) -> CoverageFractions:
        """Running means; raises if no batch has been added since the reset."""
        if self._batches == 0:
            raise ValueError("CoverageTracker has no batches since its last reset")
        return CoverageFractions(*(s / self._batches for s in self._sums))


class LossOutput(NamedTuple):
    """Every term of one batch, 0-d tensors. ``total`` carries the gradient;
    ``smooth_l1`` is unweighted (``total`` uses ``smooth_l1 (1 + u_weight
    u_mean)``); ``kl`` unweighted; ``nmi_mean`` the fusion's clipped batch-mean
    NMI (measured, even under ``nmi_override``); ``coverage_*`` the batch's own
    fractions (``lo``: y <= Q_l, ``hi``: y <= Q_h, interval: inside both)."""

    total: Tensor
    smooth_l1: Tensor
    kl: Tensor
    intscore: Tensor
    comcal: Tensor
    cal: Tensor
    sharp: Tensor
    u_mean: Tensor
    nmi_mean: Tensor
    coverage_lo: Tensor
    coverage_hi: Tensor
    interval_coverage: Tensor


def kl_to_standard_normal(mu: Tensor, cov: Tensor, chol: Tensor) -> Tensor:
    """``0.5 (tr V + mu^T mu - d - ln|V|)`` (B,) of ``N(mu, V)`` vs ``N(0, I)``;
    ``mu`` (B, d), ``cov`` (B, d, d), ``chol`` (B, d, d) its lower factor."""
    d = mu.shape[-1]
    trace = torch.diagonal(cov, dim1=-2, dim2=-1).sum(-1)
    return 0.5 * (trace + (mu * mu).sum(-1) - d - logdet_from_chol(chol))


def interval_score(y: Tensor, q_lo: Tensor, q_hi: Tensor, alpha: float) -> Tensor:
    """Eq. 7, mean over all elements (0-d)."""
    width = q_hi - q_lo
    below = (q_lo - y).clamp_min(0.0)  # (Q_l - y) 1{y < Q_l}
    above = (y - q_hi).clamp_min(0.0)  # (y - Q_h) 1{y > Q_h}
    return (width + (2.0 / alpha) * (below + above)).mean()


def _push_up(y: Tensor, q: Tensor) -> Tensor:
    return (y - q).clamp_min(0.0).mean()  # mean((y - Q) 1{y > Q})


def _push_down(y: Tensor, q: Tensor) -> Tensor:
    return (q - y).clamp_min(0.0).mean()  # mean((Q - y) 1{y < Q})


def calibration_objective(
    y: Tensor,
    q_lo: Tensor,
    q_hi: Tensor,
    running: CoverageFractions,
    config: LossConfig,
) -> Tensor:
    """CAL (eq. 8b) in the form ``config.cal`` selects (see the module docstring)."""
    if config.cal == "chung":
        cal_lo = _push_up(y, q_lo) if running.lo < config.tau_l else _push_down(y, q_lo)
        cal_hi = _push_up(y, q_hi) if running.hi < config.tau_h else _push_down(y, q_hi)
        return cal_lo + cal_hi
    zero = y.new_zeros(())
    if running.interval < config.p:
        return _push_up(y, q_lo) + _push_up(y, q_hi)
    if running.interval > config.p:
        return _push_down(y, q_lo) + _push_down(y, q_hi)
    return zero


def mcff_loss(
    y: Tensor,
    y_hat: Tensor,
    q_lo: Tensor,
    q_hi: Tensor,
    fusion: FusionOutput,
    coverage_state: CoverageTracker,
    config: LossConfig | None = None,
    update_coverage: bool = True,
) -> LossOutput:
    """The MCFF loss of one batch (docs/design.md §3).

    ``y``, ``y_hat``, ``q_lo``, ``q_hi`` (B, 8, 3) corners in metres (any equal
    shapes with B first work); ``fusion`` the batch's fused latents (B rows).
    With ``update_coverage`` (training) this batch's fractions are added to
    ``coverage_state`` first, so CAL uses the epoch's running means including
    it; without (validation), the tracker is only read, or the batch's own
    fractions are used if it is empty.
    """
    config = config or LossConfig()
    if not y.shape == y_hat.shape == q_lo.shape == q_hi.shape:
        raise ValueError(
            "y, y_hat, q_lo and q_hi must have one shape, got "
            f"{tuple(y.shape)}, {tuple(y_hat.shape)}, {tuple(q_lo.shape)}, {tuple(q_hi.shape)}"
        )
    if y.ndim == 0 or y.shape[0] == 0:
        raise ValueError(f"mcff_loss needs a non-empty batch, got shape {tuple(y.shape)}")
    if fusion.mu.shape[0] != y.shape[0]:
        raise ValueError(
            f"fusion has {fusion.mu.shape[0]} rows but the batch has {y.shape[0]} objects"
        )

    batch = coverage_fractions(y, q_lo, q_hi)
    if update_coverage:
        running = coverage_state.update(batch)
    else:
        running = coverage_state.mean() if coverage_state.num_batches else batch

    width = q_hi - q_lo
    u_mean = width.mean().detach()
    smooth_l1 = F.smooth_l1_loss(y_hat, y, beta=config.smooth_l1_beta_m)
    kl = kl_to_standard_normal(fusion.mu, fusion.cov, fusion.chol).mean()
    intscore = interval_score(y, q_lo, q_hi, config.alpha)
    sharp = width.mean()  # the p > 0.5 branch of eq. 8c
    cal = calibration_objective(y, q_lo, q_hi, running, config)
    nmi_mean = fusion.nmi.detach().clamp(0.0, 1.0).mean()
    weight = nmi_mean if config.nmi_override is None else nmi_mean.new_tensor(config.nmi_override)
    comcal = (1.0 - weight) * cal + weight * sharp
    total = smooth_l1 * (1.0 + config.u_weight * u_mean) + config.kl_weight * kl + intscore + comcal

    def as_tensor(value: float) -> Tensor:
        return y.new_tensor(value)

    return LossOutput(
        total=total,
        smooth_l1=smooth_l1,
        kl=kl,
        intscore=intscore,
        comcal=comcal,
        cal=cal,
        sharp=sharp,
        u_mean=u_mean,
        nmi_mean=nmi_mean,
        coverage_lo=as_tensor(batch.lo),
        coverage_hi=as_tensor(batch.hi),
        interval_coverage=as_tensor(batch.interval),
    )
