"""Gaussian-product fusion against closed forms (docs/design.md §2)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from detector.model.fusion import (
    GaussianHead,
    GaussianLatent,
    LatentHeadConfig,
    gaussian_product,
    robust_cholesky,
    sample_latent,
    with_nmi,
)

D = 4


def random_chol(rng: np.random.Generator, batch: int, scale: float = 1.0) -> np.ndarray:
    """(B, 4, 4) lower factors with diagonals in [0.3, 1.5] * scale."""
    chol = np.tril(rng.normal(0.0, 0.4, size=(batch, D, D)))
    idx = np.arange(D)
    chol[:, idx, idx] = rng.uniform(0.3, 1.5, size=(batch, D))
    return chol * scale


def latent(mu: np.ndarray, chol: np.ndarray) -> GaussianLatent:
    return GaussianLatent(torch.from_numpy(mu), torch.from_numpy(chol))


def numpy_reference(mus: list[np.ndarray], covs: list[np.ndarray]) -> dict[str, np.ndarray]:
    """Eq. 1-4 with explicit inverses and determinants, one sample at a time."""
    out: dict[str, list] = {"mu": [], "cov": [], "mi": [], "h": [], "nmi": []}
    for b in range(len(mus[0])):
        precisions = [np.linalg.inv(c[b]) for c in covs]
        cov = np.linalg.inv(sum(precisions))
        mu = cov @ sum(p @ m[b] for p, m in zip(precisions, mus, strict=True))
        dets = [np.linalg.det(c[b]) for c in covs]
        mi = 0.5 * np.log2(np.prod(dets) / np.linalg.det(cov))
        h = [0.5 * np.log2((2 * np.pi * np.e) ** D * det) for det in dets]
        out["mu"].append(mu)
        out["cov"].append(cov)
        out["mi"].append(mi)
        out["h"].append(h)
        out["nmi"].append(2 * mi / sum(h))
    return {k: np.array(v) for k, v in out.items()}


def test_two_identical_gaussians_halve_covariance_and_keep_mean() -> None:
    rng = np.random.default_rng(0)
    mu = rng.uniform(0, 2, size=(3, D))
    chol = random_chol(rng, 3)
    out = gaussian_product([latent(mu, chol), latent(mu, chol)])
    cov = chol @ np.swapaxes(chol, 1, 2)
    np.testing.assert_allclose(out.cov.numpy(), cov / 2, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(out.mu.numpy(), mu, rtol=1e-10)
    np.testing.assert_allclose(out.chol.numpy(), chol / math.sqrt(2), rtol=1e-9, atol=1e-12)
    # MI = 0.5 (2 ln|V| - (ln|V| - 4 ln 2)) / ln 2 = 0.5 log2|V| + 2
    logdet = np.log(np.linalg.det(cov))
    np.testing.assert_allclose(out.mi_bits.numpy(), 0.5 * logdet / np.log(2) + 2, rtol=1e-10)


def test_product_of_diagonal_gaussians_is_precision_weighted() -> None:
    mu1 = np.array([[0.2, 1.0, 1.8, 0.5]])
    mu2 = np.array([[1.2, 0.4, 0.6, 1.5]])
    var1 = np.array([[0.5, 2.0, 1.0, 0.1]])
    var2 = np.array([[1.5, 0.5, 1.0, 0.9]])
    out = gaussian_product(
        [
            latent(mu1, np.sqrt(var1)[..., None] * np.eye(D)),
            latent(mu2, np.sqrt(var2)[..., None] * np.eye(D)),
        ]
    )
    var = 1 / (1 / var1 + 1 / var2)
    mean = var * (mu1 / var1 + mu2 / var2)
    np.testing.assert_allclose(out.mu.numpy(), mean, rtol=1e-12)
    np.testing.assert_allclose(out.cov.numpy(), var[..., None] * np.eye(D), atol=1e-14)
    # Diagonal: MI is a sum over dimensions of 0.5 log2(v1 v2 / v).
    np.testing.assert_allclose(
        out.mi_bits.numpy(), 0.5 * np.log2(var1 * var2 / var).sum(-1), rtol=1e-12
    )


def test_mi_entropy_nmi_against_explicit_determinants() -> None:
    rng = np.random.default_rng(1)
    mus = [rng.uniform(0, 2, size=(6, D)) for _ in range(2)]
    chols = [random_chol(rng, 6, scale=s) for s in (0.4, 1.3)]
    covs = [c @ np.swapaxes(c, 1, 2) for c in chols]
    out = gaussian_product([latent(m, c) for m, c in zip(mus, chols, strict=True)])
    ref = numpy_reference(mus, covs)
    np.testing.assert_allclose(out.mu.numpy(), ref["mu"], rtol=1e-9)
    np.testing.assert_allclose(out.cov.numpy(), ref["cov"], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(out.mi_bits.numpy(), ref["mi"], rtol=1e-9)
    np.testing.assert_allclose(out.entropy_bits.numpy(), ref["h"], rtol=1e-9)
    np.testing.assert_allclose(out.nmi_raw.numpy(), ref["nmi"], rtol=1e-9)
    np.testing.assert_allclose(out.nmi.numpy(), np.clip(ref["nmi"], 0, 1))
    assert out.entropy_bits.shape == (6, 2)
    assert not out.fallback.any()


def test_entropy_matches_textbook_formula() -> None:
    # H = 0.5 log2((2 pi e)^d |V|); for V = diag(s^2), |V| = prod s^2.
    s = np.array([[0.5, 1.0, 2.0, 3.0]])
    out = gaussian_product([latent(np.ones((1, D)), s[..., None] * np.eye(D))])
    expected = 0.5 * np.log2((2 * np.pi * np.e) ** 4 * np.prod(s**2))
    np.testing.assert_allclose(out.entropy_bits.numpy(), [[expected]], rtol=1e-12)


def test_nmi_raw_is_unbounded_and_nmi_is_clipped() -> None:
    # A confident branch (V = 1e-4 I) beside a vague one (V = I): MI > 0 but the
    # entropies sum below 0, so the raw NMI is negative.
    tiny, unit = 0.01 * np.eye(D)[None], np.eye(D)[None]
    out = gaussian_product([latent(np.ones((1, D)), tiny), latent(np.ones((1, D)), unit)])
    assert out.mi_bits.item() > 0 and out.entropy_bits.sum().item() < 0
    assert out.nmi_raw.item() < 0 and out.nmi.item() == 0.0
    # Two identical confident branches: MI and both entropies negative, raw NMI > 1.
    out = gaussian_product([latent(np.ones((1, D)), tiny)] * 2)
    assert out.nmi_raw.item() > 1 and out.nmi.item() == 1.0


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_nmi_invariant_to_branch_order_and_common_rotation(seed: int) -> None:
    rng = np.random.default_rng(seed)
    mus = [rng.uniform(0, 2, size=(2, D)) for _ in range(2)]
    chols = [random_chol(rng, 2) for _ in range(2)]
    out = gaussian_product([latent(m, c) for m, c in zip(mus, chols, strict=True)])
    swapped = gaussian_product([latent(m, c) for m, c in zip(mus[::-1], chols[::-1], strict=True)])
    np.testing.assert_allclose(swapped.nmi_raw.numpy(), out.nmi_raw.numpy(), rtol=1e-9)
    np.testing.assert_allclose(swapped.mu.numpy(), out.mu.numpy(), rtol=1e-9)

    rotation, _ = np.linalg.qr(rng.normal(size=(D, D)))
    rotated = []
    for m, c in zip(mus, chols, strict=True):
        cov = rotation @ (c @ np.swapaxes(c, 1, 2)) @ rotation.T
        rotated.append(latent(m @ rotation.T, np.linalg.cholesky(cov)))
    turned = gaussian_product(rotated)
    np.testing.assert_allclose(turned.nmi_raw.numpy(), out.nmi_raw.numpy(), rtol=1e-8)
    np.testing.assert_allclose(turned.mi_bits.numpy(), out.mi_bits.numpy(), rtol=1e-8)
    # The joint mean is equivariant: it rotates with the inputs.
    np.testing.assert_allclose(turned.mu.numpy(), out.mu.numpy() @ rotation.T, atol=1e-9)


def test_single_branch_is_its_own_joint_with_zero_mi() -> None:
    rng = np.random.default_rng(2)
    mu, chol = rng.uniform(0, 2, size=(3, D)), random_chol(rng, 3)
    out = gaussian_product([latent(mu, chol)])
    np.testing.assert_allclose(out.mu.numpy(), mu)
    np.testing.assert_allclose(out.cov.numpy(), chol @ np.swapaxes(chol, 1, 2), rtol=1e-12)
    assert torch.all(out.mi_bits == 0) and torch.all(out.nmi == 0) and torch.all(out.nmi_raw == 0)
    assert out.entropy_bits.shape == (3, 1)


def test_three_branches_match_explicit_product() -> None:
    rng = np.random.default_rng(3)
    mus = [rng.uniform(0, 2, size=(2, D)) for _ in range(3)]
    chols = [random_chol(rng, 2) for _ in range(3)]
    covs = [c @ np.swapaxes(c, 1, 2) for c in chols]
    out = gaussian_product([latent(m, c) for m, c in zip(mus, chols, strict=True)])
    ref = numpy_reference(mus, covs)
    np.testing.assert_allclose(out.cov.numpy(), ref["cov"], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(out.mu.numpy(), ref["mu"], rtol=1e-9)


def test_float32_inputs_give_float32_outputs_close_to_float64() -> None:
    rng = np.random.default_rng(4)
    mus = [rng.uniform(0, 2, size=(4, D)) for _ in range(2)]
    chols = [random_chol(rng, 4, scale=s) for s in (0.01, 1.0)]
    out64 = gaussian_product([latent(m, c) for m, c in zip(mus, chols, strict=True)])
    out32 = gaussian_product(
        [
            latent(m.astype(np.float32), c.astype(np.float32))
            for m, c in zip(mus, chols, strict=True)
        ]
    )
    assert out32.mu.dtype == torch.float32 and out32.cov.dtype == torch.float32
    np.testing.assert_allclose(out32.mu.numpy(), out64.mu.numpy(), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(out32.nmi_raw.numpy(), out64.nmi_raw.numpy(), rtol=1e-4)


@pytest.mark.parametrize(
    "matrix",
    [
        np.diag([1.0, 0.5, 0.0, 0.0]),  # singular
        np.diag([2.0, 1.0, -1.0, 0.3]),  # indefinite
        np.ones((D, D)),  # rank one
        np.diag([1.0, 1.0, 1.0, -1e-3]),  # barely indefinite
    ],
)
def test_eigenvalue_fallback_gives_finite_positive_definite_factor(matrix: np.ndarray) -> None:
    good = np.array([[2.0, 0.3, 0, 0], [0.3, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 0.5]])
    batch = torch.from_numpy(np.stack([good, matrix]))
    out = robust_cholesky(batch, min_eigenvalue=1e-6)
    assert out.fallback.tolist() == [False, True]
    chol = out.chol.numpy()
    assert np.all(np.isfinite(chol))
    np.testing.assert_array_equal(np.triu(chol, 1), 0)
    assert np.all(np.diagonal(chol, axis1=1, axis2=2) > 0)
    np.testing.assert_allclose(chol @ np.swapaxes(chol, 1, 2), out.matrix.numpy(), atol=1e-10)
    # The failed sample is rebuilt as Q max(Lambda, 1e-6) Q^T; the good one is untouched.
    evals, evecs = np.linalg.eigh(matrix)
    rebuilt = evecs @ np.diag(np.maximum(evals, 1e-6)) @ evecs.T
    np.testing.assert_allclose(out.matrix.numpy()[1], rebuilt, atol=1e-10)
    assert np.linalg.eigvalsh(out.matrix.numpy()[1]).min() > 0.5e-6
    np.testing.assert_allclose(chol[0], np.linalg.cholesky(good), rtol=1e-12)


def test_fallback_passes_finite_gradients() -> None:
    matrix = torch.tensor(np.stack([np.eye(D), np.diag([1.0, 0.0, -1.0, 0.0])]), requires_grad=True)
    out = robust_cholesky(matrix)
    (out.chol.sum() + out.matrix.sum()).backward()
    assert matrix.grad is not None and torch.isfinite(matrix.grad).all()
    assert matrix.grad[0].abs().sum() > 0  # the healthy sample still learns


def test_gradients_match_finite_differences() -> None:
    rng = np.random.default_rng(5)
    mu1, mu2 = (torch.tensor(rng.uniform(0, 2, size=(2, D)), requires_grad=True) for _ in range(2))
    l1, l2 = (torch.tensor(random_chol(rng, 2), requires_grad=True) for _ in range(2))

    def fused(m1: torch.Tensor, c1: torch.Tensor, m2: torch.Tensor, c2: torch.Tensor):
        out = gaussian_product([GaussianLatent(m1, c1), GaussianLatent(m2, c2)])
        return out.mu, out.cov, out.chol, out.mi_bits, out.nmi_raw

    assert torch.autograd.gradcheck(fused, (mu1, l1, mu2, l2), fast_mode=True)


def test_gradients_finite_through_head_and_fusion_float32() -> None:
    torch.manual_seed(0)  # test entry point
    head_a, head_b = GaussianHead(8), GaussianHead(8)
    feats = torch.randn(5, 8) * 10
    out = gaussian_product([head_a(feats), head_b(-feats)])
    z = sample_latent(out, torch.Generator().manual_seed(0))
    (z.sum() + out.mi_bits.sum() + out.nmi_raw.sum() + out.cov.sum()).backward()
    for p in [*head_a.parameters(), *head_b.parameters()]:
        assert p.grad is not None and torch.isfinite(p.grad).all()


def test_head_bounds_mean_and_factor_for_extreme_features() -> None:
    torch.manual_seed(0)
    config = LatentHeadConfig(chol_eps=1e-3, offdiag_bound=0.5)
    head = GaussianHead(3, config)
    feats = torch.tensor([[1e4, -1e4, 0.0], [-1e4, 1e4, 1e4], [0.0, 0.0, 0.0]])
    mu, chol = head(feats)
    assert mu.shape == (3, D) and chol.shape == (3, D, D)
    assert torch.all(mu >= 0) and torch.all(mu <= 2)  # (0, 2), saturating at 1e4
    assert torch.all(torch.triu(chol, 1) == 0)
    diag = torch.diagonal(chol, dim1=1, dim2=2)
    assert torch.all(diag >= 1e-3)
    unit = chol / diag[:, :, None]  # L = diag(s) U
    assert torch.all(unit.abs() <= 1.0 + 1e-6)
    assert torch.all(torch.tril(unit, -1).abs() <= 0.5 + 1e-6)


def test_head_starts_at_the_prior() -> None:
    head = GaussianHead(16)
    torch.nn.init.zeros_(head.linear.weight)
    mu, chol = head(torch.randn(2, 16))
    torch.testing.assert_close(mu, torch.ones(2, D))
    torch.testing.assert_close(chol, torch.eye(D).expand(2, D, D))


def test_head_config_rejects_bad_values() -> None:
    with pytest.raises(ValueError, match="latent_dim"):
        LatentHeadConfig(latent_dim=3)
    with pytest.raises(ValueError, match="chol_eps"):
        LatentHeadConfig(chol_eps=0.0)
    with pytest.raises(ValueError, match="offdiag_bound"):
        LatentHeadConfig(offdiag_bound=-1.0)


def test_sample_latent_mean_at_inference_and_covariance_in_training() -> None:
    rng = np.random.default_rng(6)
    mu, chol = rng.uniform(0, 2, size=(1, D)), random_chol(rng, 1)
    out = gaussian_product([latent(mu, chol)])
    assert torch.equal(sample_latent(out, training=False), out.mu)
    big = out._replace(mu=out.mu.expand(40000, D), chol=out.chol.expand(40000, D, D))
    z = sample_latent(big, torch.Generator().manual_seed(1)).numpy()
    np.testing.assert_allclose(z.mean(0), mu[0], atol=0.03)
    np.testing.assert_allclose(np.cov(z.T), out.cov.numpy()[0], atol=0.05)
    again = sample_latent(big, torch.Generator().manual_seed(1)).numpy()
    np.testing.assert_array_equal(z, again)


def test_with_nmi_fixes_the_balance_and_keeps_raw() -> None:
    rng = np.random.default_rng(7)
    out = gaussian_product([latent(rng.uniform(0, 2, (3, D)), random_chol(rng, 3))] * 2)
    fixed = with_nmi(out, 0.5)
    assert torch.all(fixed.nmi == 0.5)
    assert torch.equal(fixed.nmi_raw, out.nmi_raw)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        with_nmi(out, 1.5)


def test_rejects_empty_and_mismatched_inputs() -> None:
    with pytest.raises(ValueError, match="at least one"):
        gaussian_product([])
    a = latent(np.ones((2, D)), np.tile(np.eye(D), (2, 1, 1)))
    b = latent(np.ones((3, D)), np.tile(np.eye(D), (3, 1, 1)))
    with pytest.raises(ValueError, match="latent 1"):
        gaussian_product([a, b])
