"""Multivariate Gaussian-product fusion of the branches' latents (paper Sec. III-A/B).

Each branch (camera, LiDAR) emits a 4D Gaussian latent ``N(mu_i, V_i)`` with
``V_i = L_i L_i^T``. The fused latent is their normalised product (paper eq. 1,
docs/design.md §2)::

    V_joint = (sum_i V_i^-1)^-1,    mu_joint = V_joint sum_i V_i^-1 mu_i

and the information terms are, in bits, from log-determinants (docs/design.md §2)::

    MI  = 0.5 (sum_i logdet V_i - logdet V_joint) / ln 2
    H_i = 0.5 (d log2(2 pi e) + logdet V_i / ln 2)
    NMI = n MI / sum_i H_i          (= 2 MI / (H_rgb + H_lidar) for n = 2)

The MI formula is eq. 2 with the product over all branches; for one branch it
is 0 by construction (the joint is that branch). NMI is not bounded to [0, 1]
(negative entropies for small covariances), so ``nmi_raw`` keeps the value and
``nmi`` is ``clip(nmi_raw, 0, 1)``, the one to weight anything with.

Numerics: the 4 x 4 algebra runs in float64 whatever the input dtype (the
precisions of confident branches reach 1e6 and more; the cost is nil at this
size) and the outputs are cast back. Precisions come from the branches'
Cholesky factors (``cholesky_inverse`` / ``cholesky_solve``), never from a
general inverse of ``V_i``. Where a Cholesky factorisation fails, the matrix is
rebuilt from its eigendecomposition with eigenvalues clamped to
``min_eigenvalue`` (1e-6, the paper's constant), see :func:`robust_cholesky`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from detector.errors import ConfigError

LATENT_DIM = 4
"""The paper's latent dimension (Sec. III-A)."""

_LN2 = math.log(2.0)
_LOG2_2PIE = math.log2(2.0 * math.pi * math.e)


class GaussianLatent(NamedTuple):
    """A batch of Gaussian latents: ``mu`` (B, d), ``chol`` (B, d, d) lower
    triangular with a strictly positive diagonal, ``V = chol @ chol^T``."""

    mu: Tensor
    chol: Tensor


class FusionOutput(NamedTuple):
    """The fused latent and its information terms (all bits).

    ``mu`` (B, d) joint mean; ``cov`` (B, d, d) joint covariance; ``chol``
    (B, d, d) its lower Cholesky factor; ``mi_bits`` (B,); ``entropy_bits``
    (B, n_branches) the branches' entropies in input order; ``nmi_raw`` (B,)
    unclipped NMI; ``nmi`` (B,) clipped to [0, 1]; ``fallback`` (B,) bool, True
    where the eigenvalue fallback rebuilt a factorisation (a diagnostic to log).
    """

    mu: Tensor
    cov: Tensor
    chol: Tensor
    mi_bits: Tensor
    entropy_bits: Tensor
    nmi_raw: Tensor
    nmi: Tensor
    fallback: Tensor


class CholeskyResult(NamedTuple):
    """``chol`` (..., d, d) lower factor of ``matrix`` (..., d, d), the input
    symmetrised or, where ``fallback`` (...,) is True, its clamped rebuild."""

    chol: Tensor
    matrix: Tensor
    fallback: Tensor


# --------------------------------------------------------------------------- head


@dataclass(frozen=True)
class LatentHeadConfig:
    """The Gaussian head shared by both encoders."""

    latent_dim: int = LATENT_DIM
    """Latent dimension; fixed to 4 by the paper (the MI / KL formulas assume it)."""
    chol_eps: float = 1e-3
    """Floor added to the softplus diagonal of the Cholesky factor, in (0, 1]."""
    offdiag_bound: float = 1.0
    """Bound on the unit-triangular factor's off-diagonals, in (0, 10]."""

    def __post_init__(self) -> None:
        if self.latent_dim != LATENT_DIM:
            raise ConfigError(
                f"LatentHeadConfig.latent_dim must be {LATENT_DIM} (the paper's 4D latent), "
                f"got {self.latent_dim}"
            )
        if not 0.0 < self.chol_eps <= 1.0:
            raise ConfigError(f"LatentHeadConfig.chol_eps must lie in (0, 1], got {self.chol_eps}")
        if not 0.0 < self.offdiag_bound <= 10.0:
            raise ConfigError(
                f"LatentHeadConfig.offdiag_bound must lie in (0, 10], got {self.offdiag_bound}"
            )


class GaussianHead(nn.Module):
    """Features (B, F) -> :class:`GaussianLatent` (paper Sec. III-A/B, docs/design.md §2).

    ``mu = softsign(a) + 1`` puts each component in (0, 2). The factor is
    ``L = diag(s) U`` with ``s = softplus(.) + chol_eps`` and ``U`` unit lower
    triangular with off-diagonals ``offdiag_bound * tanh(.)``: a row-scaled
    unit triangle, so the diagonal of ``L`` is exactly ``s > 0`` and the
    conditioning of ``L`` is at most ``max(s)/min(s)`` times that of ``U``,
    which the bound caps (for d = 4 and bound 1, ``|U^-1|`` entries are <= 4).
    Free off-diagonals of ``L`` itself would let a row with a tiny diagonal
    carry large off-diagonals, making ``V`` near-singular long before its
    diagonal says so. Initialised at the prior: ``mu = 1``, ``V`` about ``I``.
    """

    _rows: Tensor
    _cols: Tensor

    def __init__(self, in_features: int, config: LatentHeadConfig | None = None) -> None:
        super().__init__()
        self.config = config or LatentHeadConfig()
        d = self.config.latent_dim
        self.n_offdiag = d * (d - 1) // 2
        self.linear = nn.Linear(in_features, 2 * d + self.n_offdiag)
        rows, cols = torch.tril_indices(d, d, offset=-1)
        self.register_buffer("_rows", rows, persistent=False)
        self.register_buffer("_cols", cols, persistent=False)
        with torch.no_grad():
            self.linear.weight.mul_(0.1)
            self.linear.bias.zero_()
            # softplus(b) + eps = 1 at the start, so V starts near the KL prior's I.
            target = torch.tensor(1.0 - self.config.chol_eps)
            self.linear.bias[d : 2 * d] = target + torch.log(-torch.expm1(-target))

    def forward(self, features: Tensor) -> GaussianLatent:
        d = self.config.latent_dim
        out = self.linear(features)  # (B, 2d + d(d-1)/2)
        mu = F.softsign(out[:, :d]) + 1.0  # (B, d) in (0, 2)
        scale = F.softplus(out[:, d : 2 * d]) + self.config.chol_eps  # (B, d) > 0
        off = self.config.offdiag_bound * torch.tanh(out[:, 2 * d :])  # (B, d(d-1)/2)
        unit = torch.zeros(features.shape[0], d, d, dtype=out.dtype, device=out.device)
        unit[:, self._rows, self._cols] = off
        unit = unit + torch.eye(d, dtype=out.dtype, device=out.device)  # (B, d, d)
        chol = scale[:, :, None] * unit  # (B, d, d), diag = scale
        return GaussianLatent(mu=mu, chol=chol)


# ------------------------------------------------------------------------- fusion


def _symmetrise(matrix: Tensor) -> Tensor:
    return 0.5 * (matrix + matrix.mT)


def robust_cholesky(matrix: Tensor, min_eigenvalue: float = 1e-6) -> CholeskyResult:
    """Lower Cholesky factor of symmetric ``matrix`` (..., d, d), with the paper's fallback.

    Where ``torch.linalg.cholesky_ex`` fails (singular or indefinite input),
    the matrix is rebuilt as ``Q max(Lambda, min_eigenvalue) Q^T`` and its
    factor is taken from a QR of ``(Q Lambda^1/2)^T`` (``R^T`` with the signs
    made positive), which cannot fail however large the eigenvalue spread. The
    fallback is computed without gradient: ``eigh``'s backward is unbounded at
    repeated eigenvalues, which the clamping creates, so those samples pass no
    gradient to their covariance rather than a NaN.
    """
    if min_eigenvalue <= 0.0:
        raise ValueError(f"min_eigenvalue must be > 0, got {min_eigenvalue}")
    matrix = _symmetrise(matrix)
    chol, info = torch.linalg.cholesky_ex(matrix)
    failed = info != 0  # (...,)
    if not bool(failed.any()):
        return CholeskyResult(chol=chol, matrix=matrix, fallback=failed)
    d = matrix.shape[-1]
    eye = torch.eye(d, dtype=matrix.dtype, device=matrix.device)
    mask = failed[..., None, None]
    # Re-factorise with the failed samples swapped for I, so that their partial
    # (possibly non-finite) factors never enter the backward pass.
    chol = torch.linalg.cholesky(torch.where(mask, eye, matrix))
    with torch.no_grad():
        evals, evecs = torch.linalg.eigh(torch.where(mask, matrix, eye))
        evals = evals.clamp_min(min_eigenvalue)  # (..., d)
        root = evecs * evals.sqrt()[..., None, :]  # (..., d, d), root root^T = rebuilt
        rebuilt = root @ root.mT
        upper = torch.linalg.qr(root.mT).R  # root^T = Q R  =>  rebuilt = R^T R
        lower = upper.mT
        sign = torch.where(torch.diagonal(lower, dim1=-2, dim2=-1) < 0, -1.0, 1.0)
        lower = lower * sign.to(lower.dtype)[..., None, :]
    return CholeskyResult(
        chol=torch.where(mask, lower, chol),
        matrix=torch.where(mask, rebuilt, matrix),
        fallback=failed,
    )


def logdet_from_chol(chol: Tensor) -> Tensor:
    """``ln |L L^T|`` (...,) from a lower factor (..., d, d) with positive diagonal."""
    return 2.0 * torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)


def entropy_bits(logdet: Tensor, dim: int = LATENT_DIM) -> Tensor:
    """Differential entropy in bits of a ``dim``-D Gaussian from ``ln |V|`` (eq. 3)."""
    return 0.5 * (dim * _LOG2_2PIE + logdet / _LN2)


def gaussian_product(
    latents: Sequence[GaussianLatent], min_eigenvalue: float = 1e-6
) -> FusionOutput:
    """Fuse ``n >= 1`` branch latents (each ``mu`` (B, d), ``chol`` (B, d, d)).

    Eq. 1 in information form: ``P = sum_i V_i^-1`` and ``h = sum_i V_i^-1 mu_i``
    from each branch's factor, ``V_joint = P^-1`` from the factor of ``P``, then
    ``chol(V_joint)`` with the eigenvalue fallback, ``mu_joint = V_joint h``.
    With one branch (single-modality ablations) the joint is that branch and
    MI = NMI = 0. See the module docstring for MI, H and NMI.
    """
    if len(latents) == 0:
        raise ValueError("gaussian_product needs at least one latent, got none")
    mu0, chol0 = latents[0]
    if mu0.ndim != 2 or chol0.shape != (*mu0.shape, mu0.shape[-1]):
        raise ValueError(
            f"latent mu must be (B, d) and chol (B, d, d), got {tuple(mu0.shape)} "
            f"and {tuple(chol0.shape)}"
        )
    for i, (mu, chol) in enumerate(latents):
        if mu.shape != mu0.shape or chol.shape != chol0.shape:
            raise ValueError(
                f"latent {i} has shapes {tuple(mu.shape)}, {tuple(chol.shape)}; "
                f"latent 0 has {tuple(mu0.shape)}, {tuple(chol0.shape)}"
            )
    dtype = mu0.dtype
    n, d = len(latents), mu0.shape[-1]
    mus = torch.stack([lat.mu for lat in latents]).double()  # (n, B, d)
    chols = torch.stack([lat.chol for lat in latents]).double()  # (n, B, d, d)
    chols = torch.tril(chols)
    logdets = logdet_from_chol(chols)  # (n, B)

    if n == 1:
        # The branch's own factor is already a valid lower factor of the joint.
        result = CholeskyResult(
            chol=chols[0],
            matrix=chols[0] @ chols[0].mT,
            fallback=torch.zeros(mus.shape[1], dtype=torch.bool, device=mus.device),
        )
        mu_joint = mus[0]
        fallback = result.fallback
    else:
        precision = _symmetrise(torch.cholesky_inverse(chols).sum(0))  # (B, d, d)
        info = torch.cholesky_solve(mus[..., None], chols).sum(0)  # (B, d, 1)
        chol_p = robust_cholesky(precision, min_eigenvalue)
        cov = torch.cholesky_inverse(chol_p.chol)  # (B, d, d)
        result = robust_cholesky(cov, min_eigenvalue)
        mu_joint = (result.matrix @ info).squeeze(-1)  # (B, d)
        fallback = chol_p.fallback | result.fallback

    logdet_joint = logdet_from_chol(result.chol)  # (B,)
    entropies = entropy_bits(logdets, d)  # (n, B)
    if n == 1:
        mi = torch.zeros_like(logdet_joint)
        nmi_raw = torch.zeros_like(logdet_joint)
    else:
        mi = 0.5 * (logdets.sum(0) - logdet_joint) / _LN2  # (B,)
        total_entropy = entropies.sum(0)
        # Keep 0/0 (MI = 0 at zero total entropy) from turning into NaN.
        safe = torch.where(
            total_entropy.abs() < 1e-12, torch.ones_like(total_entropy), total_entropy
        )
        nmi_raw = torch.where(total_entropy.abs() < 1e-12, torch.zeros_like(mi), n * mi / safe)
    return FusionOutput(
        mu=mu_joint.to(dtype),
        cov=result.matrix.to(dtype),
        chol=result.chol.to(dtype),
        mi_bits=mi.to(dtype),
        entropy_bits=entropies.mT.to(dtype),
        nmi_raw=nmi_raw.to(dtype),
        nmi=nmi_raw.clamp(0.0, 1.0).to(dtype),
        fallback=fallback,
    )


def with_nmi(fusion: FusionOutput, value: float) -> FusionOutput:
    """The fixed-balance ablation: ``nmi`` set to ``value`` in [0, 1] for every
    sample (``nmi_raw`` keeps the measured value for diagnostics)."""
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"fixed NMI must lie in [0, 1], got {value}")
    return fusion._replace(nmi=torch.full_like(fusion.nmi, value))


def sample_latent(
    fusion: FusionOutput, generator: torch.Generator | None = None, training: bool = True
) -> Tensor:
    """The decoder's latent (B, d): ``mu + chol @ eps`` with ``eps ~ N(0, I)``
    when ``training`` (docs/design.md §2), else the Monte-Carlo-free ``mu``.

    ``generator=None`` draws from torch's default generator, which only an
    entry point may seed.
    """
    if not training:
        return fusion.mu
    eps = torch.randn(
        fusion.mu.shape, generator=generator, dtype=fusion.mu.dtype, device=fusion.mu.device
    )
    return fusion.mu + (fusion.chol @ eps[..., None]).squeeze(-1)
