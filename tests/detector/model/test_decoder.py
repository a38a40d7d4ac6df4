"""The decoder's box parametrisation against the numpy geometry."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from detector.boxes.geometry import boxes_to_corners
from detector.model.decoder import BoxDecoder, DecoderConfig, box_corners, rotate_y
from detector.model.roi import rotation_y


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_box_corners_match_the_numpy_geometry(seed):
    rng = np.random.default_rng(seed)
    boxes = np.c_[rng.uniform(1, 3, (5, 3)), rng.normal(0, 10, (5, 3)), rng.uniform(-4, 4, 5)]
    ours = box_corners(torch.from_numpy(boxes)).numpy()
    np.testing.assert_allclose(ours, boxes_to_corners(boxes), atol=1e-10)


def test_rotate_y_matches_the_rotation_matrix():
    angle = np.array([0.3, -1.2])
    points = np.random.default_rng(0).normal(size=(2, 8, 3))
    expected = np.einsum("kij,kcj->kci", rotation_y(angle), points)
    ours = rotate_y(torch.from_numpy(points), torch.from_numpy(angle)).numpy()
    np.testing.assert_allclose(ours, expected, atol=1e-12)


def test_outputs_are_ordered_cuboids_consistent_with_their_boxes():
    torch.manual_seed(0)
    decoder = BoxDecoder()
    b = 6
    out = decoder(
        torch.rand(b, 4) * 2, torch.randn(b, 9), torch.randn(b, 3) * 5, torch.rand(b) - 0.5
    )
    assert (out.q_lo <= out.corners).all() and (out.corners <= out.q_hi).all()
    torch.testing.assert_close(box_corners(out.boxes), out.corners, atol=1e-5, rtol=1e-5)
    assert torch.isfinite(out.score_logit).all()


def test_an_untrained_decoder_puts_a_mean_sized_car_at_the_centroid():
    decoder = BoxDecoder()
    with torch.no_grad():
        decoder.mlp[-1].weight.zero_()
    angle = torch.tensor([0.4])
    centroid = torch.tensor([[0.0, 1.6, 15.0]])
    out = decoder(torch.ones(1, 4), torch.zeros(1, 9), centroid, angle)
    torch.testing.assert_close(out.boxes[0, :3], torch.tensor([1.53, 1.63, 3.88]))
    torch.testing.assert_close(out.boxes[0, 3:6], rotate_y(centroid, angle)[0])
    torch.testing.assert_close(out.boxes[0, 6], angle[0])
    torch.testing.assert_close(out.q_hi - out.corners, torch.full((1, 8, 3), 0.5))


def test_bad_config_names_the_field():
    with pytest.raises(ValueError, match="hidden"):
        DecoderConfig(hidden=0)
    with pytest.raises(ValueError, match="centre_scale_m"):
        DecoderConfig(centre_scale_m=(1.0, -1.0, 1.0))


def test_size_is_unbiased_under_symmetric_output_noise():
    # Training decodes sampled latents, inference their mean: the size map must be
    # linear in the network output, or zero-mean noise biases the inferred size.
    decoder = BoxDecoder()
    base = torch.zeros(1, 57)
    base[0, 3:6] = torch.tensor([0.1, -0.05, 0.4])
    base[0, 6] = 1.0
    noise = torch.zeros(20000, 57)
    noise[:, 3:6] = torch.randn(20000, 3, generator=torch.Generator().manual_seed(0)) * 0.3

    class Fixed(torch.nn.Module):
        def __init__(self, out: torch.Tensor) -> None:
            super().__init__()
            self.out = out

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.out

    def decode(out: torch.Tensor) -> torch.Tensor:
        decoder.mlp = Fixed(out)
        b = out.shape[0]
        return decoder(
            torch.ones(b, 4), torch.zeros(b, 9), torch.full((b, 3), 10.0), torch.zeros(b)
        ).boxes

    torch.testing.assert_close(
        decode(base + noise)[:, :3].mean(0), decode(base)[0, :3], atol=0.01, rtol=0
    )


def test_point_extents_widen_the_decoder_input():
    b = 4
    gen = torch.Generator().manual_seed(0)
    z, geometry = torch.rand(b, 4, generator=gen) * 2, torch.randn(b, 12, generator=gen)
    centroid, angle = torch.randn(b, 3, generator=gen), torch.rand(b, generator=gen)
    plain = BoxDecoder()
    assert plain.mlp[0].in_features == 4 + 9
    with_extents = BoxDecoder(DecoderConfig(point_extents=True))
    assert with_extents.mlp[0].in_features == 4 + 12
    other = geometry.clone()
    other[:, 9:] += 1.0  # different extents, same first nine columns
    a = with_extents(z, geometry, centroid, angle).corners
    assert not torch.allclose(a, with_extents(z, other, centroid, angle).corners)
    # Each decoder takes exactly its own width, and names the option otherwise.
    with pytest.raises(ValueError, match="point_extents=True"):
        with_extents(z, geometry[:, :9], centroid, angle)
    with pytest.raises(ValueError, match="point_extents=False"):
        plain(z, geometry, centroid, angle)
