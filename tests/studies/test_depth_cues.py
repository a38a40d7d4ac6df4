"""studies/depth_cues.py: the closed-form cues and the per-group summary."""

from __future__ import annotations

import numpy as np
from depth_cues import ground_plane_depth, height_depth, markdown, summarise

FY, CY, HEIGHT = 720.0, 187.0, 1.65


def test_ground_plane_depth_inverts_the_projection_of_a_ground_point() -> None:
    z = np.array([5.0, 20.0, 60.0])
    bottom = CY + FY * HEIGHT / z  # a ground point y = HEIGHT below the camera, at depth z
    np.testing.assert_allclose(ground_plane_depth(bottom, FY, CY, HEIGHT), z)
    # On or above the horizon no ground point is imaged.
    assert np.all(np.isinf(ground_plane_depth(np.array([CY, CY - 3.0]), FY, CY, HEIGHT)))


def test_height_depth_is_the_pinhole_size_relation() -> None:
    np.testing.assert_allclose(height_depth(np.array([72.0, 36.0]), FY, 1.5), [15.0, 30.0])


def rows_for(z: np.ndarray, bottom_error_px: np.ndarray, z_net: np.ndarray) -> dict:
    n = len(z)
    bottom = CY + FY * HEIGHT / z
    top = bottom - FY * 1.575 / z
    return {
        "weather": np.array(["fog"] * n, dtype=object),
        "z": z,
        "y": np.full(n, HEIGHT),
        "z_net": z_net,
        "points": np.zeros(n),
        "l": np.zeros(n),
        "t": top,
        "r": np.ones(n),
        "b": bottom + bottom_error_px,
        "gt_l": np.zeros(n),
        "gt_t": top,
        "gt_r": np.ones(n),
        "gt_b": bottom,
        "fy": np.full(n, FY),
        "cy": np.full(n, CY),
    }


def test_summary_scores_exact_cues_at_zero_and_a_biased_network_by_its_bias() -> None:
    z = np.array([25.0, 30.0, 35.0, 40.0])
    summary = summarise(rows_for(z, np.zeros(4), z + 3.0))
    (entry,) = summary
    assert (entry["depth_m"], entry["points"], entry["cars"]) == ("20-45", "< 5", 4)
    assert entry["network"] == (3.0, 1.0)  # every box 3 m deep: all off by more than 2 m
    for cue in ("ground", "ground, true 2D box", "height", "height, true 2D box"):
        assert entry[cue][0] < 1e-9 and entry[cue][1] == 0.0
    assert "| fog | 20-45 | < 5 | 4 | 3.00 / 1.00 |" in markdown(summary)


def test_a_one_pixel_bottom_error_costs_the_ground_cue_about_z_squared_over_fy_h() -> None:
    z = np.full(3, 30.0)
    entry = summarise(rows_for(z, np.array([-1.0, 0.0, 1.0]), z))[0]
    expected = 30.0 - FY * HEIGHT / (FY * HEIGHT / 30.0 + 1.0)  # about z^2 / (fy h)
    assert abs(entry["ground"][0] - expected) < 0.05
    assert entry["ground, true 2D box"][0] < 1e-9
