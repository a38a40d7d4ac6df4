"""Camera (MobileNetV2-style) and LiDAR (PointNet) branches."""

from __future__ import annotations

from typing import Any

import pytest
import torch

from detector.model.camera_encoder import CameraEncoder, CameraEncoderConfig, make_divisible
from detector.model.fusion import GaussianLatent, gaussian_product
from detector.model.pointnet import PointNet, PointNetConfig
from detector.model.roi import crop_rois

D = 4


@pytest.fixture(scope="module")
def camera() -> CameraEncoder:
    torch.manual_seed(0)  # test entry point
    return CameraEncoder().eval()


@pytest.fixture(scope="module")
def pointnet() -> PointNet:
    torch.manual_seed(1)
    return PointNet().eval()


def assert_valid_latent(out: GaussianLatent, batch: int) -> None:
    mu, chol = out
    assert mu.shape == (batch, D) and chol.shape == (batch, D, D)
    assert torch.isfinite(mu).all() and torch.isfinite(chol).all()
    assert torch.all(mu > 0) and torch.all(mu < 2)
    assert torch.all(torch.triu(chol, 1) == 0)
    assert torch.all(torch.diagonal(chol, dim1=1, dim2=2) > 0)


def test_camera_latent_is_valid_for_random_black_and_white_crops(camera: CameraEncoder) -> None:
    s = camera.config.crop_size_px
    gen = torch.Generator().manual_seed(0)
    crops = torch.cat(
        [torch.rand(3, 3, s, s, generator=gen), torch.zeros(1, 3, s, s), torch.ones(1, 3, s, s)]
    )
    with torch.no_grad():
        assert_valid_latent(camera(crops), 5)
    camera.train()
    try:
        out = camera(crops)
        assert_valid_latent(out, 5)
        (out.mu.sum() + out.chol.sum()).backward()
        grads = [p.grad for p in camera.parameters() if p.grad is not None]
        assert grads and all(torch.isfinite(g).all() for g in grads)
    finally:
        camera.zero_grad(set_to_none=True)
        camera.eval()


def test_camera_output_of_one_crop_does_not_depend_on_the_batch(camera: CameraEncoder) -> None:
    # GroupNorm acts per sample: an object's latent ignores its neighbours.
    s = camera.config.crop_size_px
    crops = torch.rand(4, 3, s, s, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        together = camera(crops)
        alone = camera(crops[2:3])
    torch.testing.assert_close(together.mu[2:3], alone.mu, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(together.chol[2:3], alone.chol, rtol=1e-5, atol=1e-6)


def test_camera_rejects_a_wrong_crop_size(camera: CameraEncoder) -> None:
    with pytest.raises(ValueError, match="crops must be"):
        camera(torch.zeros(1, 3, 17, 17))


def test_camera_config_validation() -> None:
    cases: list[tuple[dict[str, Any], str]] = [
        ({"crop_size_px": 8}, "crop_size_px"),
        ({"width_multiplier": 0.0}, "width_multiplier"),
        ({"blocks": ((6, 24, 1, 3),)}, "blocks"),
        ({"blocks": ()}, "blocks"),
        ({"norm_groups": 0}, "norm_groups"),
        ({"crop_size_px": 16, "blocks": ((1, 8, 1, 2),) * 4}, "total stride"),
    ]
    for kwargs, field in cases:
        with pytest.raises(ValueError, match=field):
            CameraEncoderConfig(**kwargs)


def test_make_divisible_known_values() -> None:
    assert make_divisible(32 * 0.5) == 16
    assert make_divisible(16 * 0.35) == 8
    assert make_divisible(96 * 0.35) == 32  # 33.6 -> 32 (within 10 %)
    assert make_divisible(24 * 0.5) == 16  # 12 rounds up to 16 (8 is > 10 % below)


def test_encoders_are_small(camera: CameraEncoder, pointnet: PointNet) -> None:
    n_camera = sum(p.numel() for p in camera.parameters())
    n_points = sum(p.numel() for p in pointnet.parameters())
    assert 10_000 < n_camera < 150_000
    assert 10_000 < n_points < 100_000


def test_pointnet_latent_is_valid_including_empty_frustums(pointnet: PointNet) -> None:
    gen = torch.Generator().manual_seed(2)
    n = pointnet.config.num_points
    points = torch.randn(4, n, 4, generator=gen) * 5
    mask = torch.rand(4, n, generator=gen) > 0.5
    mask[2] = False  # empty frustum
    mask[3] = False
    mask[3, 0] = True  # a single point
    points[2] = float("nan")  # garbage behind the mask must not leak
    out = pointnet(points, mask)
    assert_valid_latent(out, 4)
    (out.mu.sum() + out.chol.sum()).backward()
    for p in pointnet.parameters():
        assert p.grad is None or torch.isfinite(p.grad).all()
    assert pointnet.empty_feature.grad is not None
    pointnet.zero_grad(set_to_none=True)


def test_pointnet_empty_frustums_share_the_learned_feature(pointnet: PointNet) -> None:
    n = pointnet.config.num_points
    points = torch.randn(2, n, 4, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        out = pointnet(points, torch.zeros(2, n, dtype=torch.bool))
    torch.testing.assert_close(out.mu[0], out.mu[1])
    torch.testing.assert_close(out.chol[0], out.chol[1])


def test_pointnet_is_permutation_invariant_and_ignores_masked_points(pointnet: PointNet) -> None:
    gen = torch.Generator().manual_seed(4)
    n = pointnet.config.num_points
    points = torch.randn(3, n, 4, generator=gen)
    mask = torch.rand(3, n, generator=gen) > 0.3
    with torch.no_grad():
        base = pointnet(points, mask)
        perm = torch.randperm(n, generator=gen)
        permuted = pointnet(points[:, perm], mask[:, perm])
        garbage = torch.where(mask[..., None], points, torch.randn(3, n, 4, generator=gen) * 100)
        masked_changed = pointnet(garbage, mask)
        # Extra padding rows (N grows) change nothing either.
        padded = pointnet(
            torch.cat([points, torch.randn(3, 7, 4, generator=gen)], dim=1),
            torch.cat([mask, torch.zeros(3, 7, dtype=torch.bool)], dim=1),
        )
    for other in (permuted, masked_changed, padded):
        torch.testing.assert_close(other.mu, base.mu, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(other.chol, base.chol, rtol=1e-5, atol=1e-6)


def test_pointnet_frustum_in_a_batch_equals_its_valid_points_alone(pointnet: PointNet) -> None:
    # The valid points of the whole batch are packed together through the MLP:
    # each frustum must still pool only its own points, whatever its neighbours hold.
    gen = torch.Generator().manual_seed(5)
    n = pointnet.config.num_points
    points = torch.randn(3, n, 4, generator=gen)
    mask = torch.zeros(3, n, dtype=torch.bool)
    mask[0, :200] = True
    mask[1, 10:13] = True
    mask[2, torch.randperm(n, generator=gen)[:50]] = True
    with torch.no_grad():
        batch = pointnet(points, mask)
        for i in range(3):
            alone_points = torch.zeros(1, n, 4)
            alone_mask = torch.zeros(1, n, dtype=torch.bool)
            valid = points[i, mask[i]]
            alone_points[0, : len(valid)] = valid
            alone_mask[0, : len(valid)] = True
            alone = pointnet(alone_points, alone_mask)
            torch.testing.assert_close(batch.mu[i], alone.mu[0], rtol=1e-5, atol=1e-6)
            torch.testing.assert_close(batch.chol[i], alone.chol[0], rtol=1e-5, atol=1e-6)


def test_pointnet_rejects_bad_shapes(pointnet: PointNet) -> None:
    with pytest.raises(ValueError, match="points must be"):
        pointnet(torch.zeros(1, 8, 3), torch.ones(1, 8, dtype=torch.bool))
    with pytest.raises(ValueError, match="mask must be"):
        pointnet(torch.zeros(1, 8, 4), torch.ones(1, 9, dtype=torch.bool))
    with pytest.raises(ValueError, match="mlp_channels"):
        PointNetConfig(mlp_channels=())
    with pytest.raises(ValueError, match="in_channels"):
        PointNetConfig(in_channels=2)


def test_branches_fuse_end_to_end(camera: CameraEncoder, pointnet: PointNet) -> None:
    s, n = camera.config.crop_size_px, pointnet.config.num_points
    with torch.no_grad():
        rgb = camera(torch.zeros(2, 3, s, s))
        lidar = pointnet(torch.zeros(2, n, 4), torch.zeros(2, n, dtype=torch.bool))
        out = gaussian_product([rgb, lidar])
    assert all(torch.isfinite(t).all() for t in out[:-1])
    assert torch.all((out.nmi >= 0) & (out.nmi <= 1))


def test_crop_rois_identity_and_outside_is_black() -> None:
    image = torch.rand(3, 8, 8, generator=torch.Generator().manual_seed(5))
    whole = crop_rois(image, torch.tensor([[0.0, 0.0, 8.0, 8.0]]), 8)
    torch.testing.assert_close(whole[0], image)
    # Box [0, 4] x [0, 8] at 4 x 4: samples at x = 0.5 .. 3.5 px (the first four
    # pixel centres) and y = 1, 3, 5, 7 px (halfway between row pairs).
    left = crop_rois(image, torch.tensor([[0.0, 0.0, 4.0, 8.0]]), 4)
    torch.testing.assert_close(left[0], 0.5 * (image[:, 0::2, :4] + image[:, 1::2, :4]))
    outside = crop_rois(image, torch.tensor([[8.0, 0.0, 16.0, 8.0]]), 8)
    torch.testing.assert_close(outside, torch.zeros(1, 3, 8, 8))
    assert crop_rois(image, torch.zeros(0, 4), 8).shape == (0, 3, 8, 8)
