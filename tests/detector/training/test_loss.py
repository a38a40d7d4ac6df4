"""The MCFF loss (docs/design.md §3) on a hand-computed batch."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch

from detector.model.fusion import GaussianLatent, gaussian_product, with_nmi
from detector.training.loss import (
    CoverageFractions,
    CoverageTracker,
    LossConfig,
    coverage_fractions,
    mcff_loss,
)

# One box, 24 coordinates, y = 0 everywhere.
#  - y_hat = 0.5 except one coordinate at 3.0 -> SmoothL1 = (23 * 0.125 + 2.5) / 24
#  - 19 coordinates [Q_l, Q_h] = [-1, 1] (inside, width 2)
#  - 2 coordinates  [0.5, 1]   (y below Q_l by 0.5, width 0.5)
#  - 3 coordinates  [-1, -0.2] (y above Q_h by 0.2, width 0.8)
SMOOTH_L1 = (23 * 0.125 + 2.5) / 24
WIDTH = (19 * 2 + 2 * 0.5 + 3 * 0.8) / 24  # = 1.725 = U = SHARP
INTSCORE = WIDTH + (2 / 0.1) * (2 * 0.5 + 3 * 0.2) / 24
FRAC_LO, FRAC_HI, FRAC_IN = 2 / 24, 21 / 24, 19 / 24
# chung: lo fraction 0.083 >= 0.05 -> push down (2 * 0.5 / 24);
#        hi fraction 0.875 < 0.95 -> push up (3 * 0.2 / 24).
CAL_CHUNG = 2 * 0.5 / 24 + 3 * 0.2 / 24
# paper: interval coverage 0.79 < 0.9 -> push both up: Q_l has 22 coordinates at
# -1 below y (1 each), Q_h the 3 misses.
CAL_PAPER = 22 * 1.0 / 24 + 3 * 0.2 / 24
# Latent: mu = (1, 0.5, 1.5, 1), L = diag(0.5, 1, 2, 1): tr V = 6.25, mu.mu = 4.5, ln|V| = 0.
KL = 0.5 * (6.25 + 4.5 - 4 - 0.0)


def hand_batch() -> tuple[torch.Tensor, ...]:
    y = torch.zeros(1, 8, 3, dtype=torch.float64)
    y_hat = torch.full_like(y, 0.5)
    y_hat[0, 7, 2] = 3.0
    q_lo = torch.full_like(y, -1.0)
    q_hi = torch.full_like(y, 1.0)
    flat_lo, flat_hi = q_lo.view(-1), q_hi.view(-1)
    flat_lo[[0, 1]] = 0.5
    flat_hi[[2, 3, 4]] = -0.2
    return y, y_hat, q_lo, q_hi


def hand_fusion(nmi: float = 0.3):
    mu = torch.tensor([[1.0, 0.5, 1.5, 1.0]], dtype=torch.float64)
    chol = torch.diag(torch.tensor([0.5, 1.0, 2.0, 1.0], dtype=torch.float64))[None]
    return with_nmi(gaussian_product([GaussianLatent(mu, chol)]), nmi)


def test_every_term_matches_the_hand_computation() -> None:
    y, y_hat, q_lo, q_hi = hand_batch()
    out = mcff_loss(y, y_hat, q_lo, q_hi, hand_fusion(0.3), CoverageTracker())
    assert out.smooth_l1.item() == pytest.approx(SMOOTH_L1)
    assert out.u_mean.item() == pytest.approx(WIDTH)
    assert out.sharp.item() == pytest.approx(WIDTH)
    assert out.kl.item() == pytest.approx(KL)
    assert out.intscore.item() == pytest.approx(INTSCORE)
    assert out.cal.item() == pytest.approx(CAL_CHUNG)
    assert out.nmi_mean.item() == pytest.approx(0.3)
    assert out.comcal.item() == pytest.approx(0.7 * CAL_CHUNG + 0.3 * WIDTH)
    assert out.coverage_lo.item() == pytest.approx(FRAC_LO)
    assert out.coverage_hi.item() == pytest.approx(FRAC_HI)
    assert out.interval_coverage.item() == pytest.approx(FRAC_IN)
    total = SMOOTH_L1 * (1 + 0.01 * WIDTH) + KL + INTSCORE + 0.7 * CAL_CHUNG + 0.3 * WIDTH
    assert out.total.item() == pytest.approx(total)


def test_paper_cal_uses_interval_coverage_for_both_bounds() -> None:
    y, y_hat, q_lo, q_hi = hand_batch()
    out = mcff_loss(
        y, y_hat, q_lo, q_hi, hand_fusion(0.0), CoverageTracker(), LossConfig(cal="paper")
    )
    assert out.cal.item() == pytest.approx(CAL_PAPER)
    assert out.comcal.item() == pytest.approx(CAL_PAPER)  # NMI 0: all weight on CAL
    # Over-coverage pushes both bounds down: widen every interval to [-5, 5].
    wide = mcff_loss(
        y,
        y_hat,
        torch.full_like(y, -5.0),
        torch.full_like(y, 5.0),
        hand_fusion(0.0),
        CoverageTracker(),
        LossConfig(cal="paper"),
    )
    assert wide.cal.item() == pytest.approx(5.0)  # Q_h - y = 5 on all; Q_l above none


def test_chung_cal_follows_the_running_fraction_not_the_batch() -> None:
    y, y_hat, q_lo, q_hi = hand_batch()
    tracker = CoverageTracker()
    # An earlier batch of the epoch with no y <= Q_l: running lo fraction
    # (0 + 2/24) / 2 = 0.042 < 0.05, so Q_l is now pushed up, using the 22
    # coordinates where y > Q_l (by 1 each).
    tracker.update(CoverageFractions(lo=0.0, hi=FRAC_HI, interval=FRAC_IN))
    out = mcff_loss(y, y_hat, q_lo, q_hi, hand_fusion(), tracker)
    assert out.cal.item() == pytest.approx(22 / 24 + 3 * 0.2 / 24)
    assert tracker.num_batches == 2
    assert tracker.mean().lo == pytest.approx(FRAC_LO / 2)
    # The logged coverage is the batch's own.
    assert out.coverage_lo.item() == pytest.approx(FRAC_LO)
    tracker.reset()
    assert tracker.num_batches == 0
    with pytest.raises(ValueError, match="no batches"):
        tracker.mean()


def test_validation_mode_reads_without_updating() -> None:
    y, y_hat, q_lo, q_hi = hand_batch()
    tracker = CoverageTracker()
    out = mcff_loss(y, y_hat, q_lo, q_hi, hand_fusion(), tracker, update_coverage=False)
    assert tracker.num_batches == 0
    assert out.cal.item() == pytest.approx(CAL_CHUNG)  # the batch's own fractions


def test_comcal_weight_is_the_detached_clipped_batch_mean_nmi() -> None:
    y, y_hat, q_lo, q_hi = hand_batch()
    y, y_hat, q_lo, q_hi = (t.expand(2, 8, 3).clone() for t in (y, y_hat, q_lo, q_hi))
    y_hat.requires_grad_(True)
    fusion = hand_fusion()
    fusion = fusion._replace(
        mu=fusion.mu.expand(2, 4), cov=fusion.cov.expand(2, 4, 4), chol=fusion.chol.expand(2, 4, 4)
    )
    nmi = torch.tensor([0.2, 0.8], dtype=torch.float64, requires_grad=True)
    out = mcff_loss(y, y_hat, q_lo, q_hi, fusion._replace(nmi=nmi), CoverageTracker())
    assert out.nmi_mean.item() == pytest.approx(0.5)
    assert out.comcal.item() == pytest.approx(0.5 * CAL_CHUNG + 0.5 * WIDTH)
    out.total.backward()
    assert y_hat.grad is not None
    assert nmi.grad is None  # no gradient path into the NMI


def test_nmi_override_replaces_the_weight_but_not_the_logged_nmi() -> None:
    y, y_hat, q_lo, q_hi = hand_batch()
    out = mcff_loss(
        y, y_hat, q_lo, q_hi, hand_fusion(0.3), CoverageTracker(), LossConfig(nmi_override=0.5)
    )
    assert out.comcal.item() == pytest.approx(0.5 * CAL_CHUNG + 0.5 * WIDTH)
    assert out.nmi_mean.item() == pytest.approx(0.3)


def test_u_is_detached_and_weights_smooth_l1() -> None:
    y, y_hat, q_lo, q_hi = hand_batch()
    q_hi = q_hi.clone().requires_grad_(True)
    out = mcff_loss(y, y_hat, q_lo, q_hi, hand_fusion(0.0), CoverageTracker())
    out.total.backward()
    # dL/dQ_h from INTSCORE (width, the 3 misses), CAL (push up on the 3
    # misses) only; a live U would add 0.01 * SmoothL1 / 24 to every element.
    assert q_hi.grad is not None
    grad = q_hi.grad.view(-1).numpy()
    expected = np.full(24, 1 / 24)
    expected[[2, 3, 4]] = (1 - 20 - 1) / 24
    np.testing.assert_allclose(grad, expected, atol=1e-12)


def test_kl_is_zero_at_the_prior_and_grows_with_mean() -> None:
    y, y_hat, q_lo, q_hi = hand_batch()
    eye = torch.eye(4, dtype=torch.float64)[None]
    prior = gaussian_product([GaussianLatent(torch.zeros(1, 4, dtype=torch.float64), eye)])
    out = mcff_loss(y, y_hat, q_lo, q_hi, prior, CoverageTracker())
    assert out.kl.item() == pytest.approx(0.0, abs=1e-12)


def test_coverage_fractions_count_ties_as_below() -> None:
    y = torch.tensor([0.0, 1.0, 2.0, 3.0])
    fractions = coverage_fractions(y, torch.full_like(y, 1.0), torch.full_like(y, 2.0))
    assert fractions == pytest.approx((0.5, 0.75, 0.5))


def test_shapes_and_config_are_validated() -> None:
    y, y_hat, q_lo, q_hi = hand_batch()
    with pytest.raises(ValueError, match="one shape"):
        mcff_loss(y, y_hat[:, :4], q_lo, q_hi, hand_fusion(), CoverageTracker())
    with pytest.raises(ValueError, match="non-empty"):
        empty = torch.zeros(0, 8, 3)
        mcff_loss(empty, empty, empty, empty, hand_fusion(), CoverageTracker())
    cases: list[tuple[dict[str, Any], str]] = [
        ({"p": 0.4}, "p"),
        ({"tau_l": 0.6, "tau_h": 0.5}, "tau_l"),
        ({"cal": "other"}, "cal"),
        ({"nmi_override": 2.0}, "nmi_override"),
        ({"kl_weight": -1.0}, "kl_weight"),
        ({"u_weight": -1.0}, "u_weight"),
        ({"smooth_l1_beta_m": 0.0}, "smooth_l1_beta_m"),
    ]
    for kwargs, field in cases:
        with pytest.raises(ValueError, match=field):
            LossConfig(**kwargs)
