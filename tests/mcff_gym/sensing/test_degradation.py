from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mcff_gym.sensing.degradation import (
    FOG_AIRLIGHT_DN,
    FOG_VISIBILITY_AT_FULL_SEVERITY_M,
    KOSCHMIEDER_LN_CONTRAST,
    PRESET_NAMES,
    RAIN_LIDAR_DROPOUT,
    SPURIOUS_VEHICLE_ID,
    WEATHER_PRESETS,
    Degradation,
    DegradationConfig,
    SeveritySchedule,
    draw_mix_preset,
    fog_camera,
    fog_extinction_per_m,
    fog_lidar,
    lidar_ring_dropout,
    lidar_sector_dropout,
    make_scan,
    night_camera,
    noisy_tone_map,
    rain_lidar,
    tone_noise_table,
    unit_noise,
)

H, W, N_BEAMS = 128, 416, 64
SKY_M = 200.0


def make_scene(seed: int = 0, n_points: int = 20_000):
    """A textured image over a road-like depth map and a ring-structured sweep."""
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    rows = np.arange(H, dtype=np.float32)
    # Sky above the horizon row, ground depth falling toward the bottom.
    horizon = H // 3
    ground = 1.65 * 400.0 / np.maximum(rows - horizon, 1.0)
    depth_rows = np.where(rows <= horizon, SKY_M, np.minimum(ground, SKY_M))
    depth = np.broadcast_to(depth_rows[:, None], (H, W)).astype(np.float32).copy()
    beam = rng.integers(0, N_BEAMS, n_points).astype(np.int16)
    elevation = np.deg2rad(2.0 - 26.8 * beam / (N_BEAMS - 1))
    azimuth = rng.uniform(-np.pi, np.pi, n_points)
    r = rng.uniform(2.0, 80.0, n_points)
    points = np.stack(
        [
            r * np.cos(elevation) * np.cos(azimuth),
            r * np.cos(elevation) * np.sin(azimuth),
            r * np.sin(elevation),
            rng.uniform(0.0, 1.0, n_points),
        ],
        axis=1,
    ).astype(np.float32)
    vehicle_id = np.arange(n_points, dtype=np.int32)  # unique: a kept row names its source
    return rgb, depth, points, beam, vehicle_id


SCENE = make_scene()


def luminance_std(rgb: np.ndarray) -> float:
    return float((rgb.astype(np.float64) @ [0.299, 0.587, 0.114]).std())


def episode(preset: str, severity: float, seed: int, **kwargs) -> Degradation:
    deg = Degradation(DegradationConfig(preset=preset, severity=severity, **kwargs))
    deg.reset(np.random.default_rng(seed))
    return deg


def seed_with_mode(preset: str, attribute: str, mode: str) -> int:
    for seed in range(100):
        if getattr(episode(preset, 1.0, seed), attribute) == mode:
            return seed
    raise AssertionError(f"no seed gives {attribute}={mode}")


# --- fog ---------------------------------------------------------------------


def test_fog_lowers_contrast_and_returns_monotonically_in_severity():
    grid = [0.0, 0.1, 0.25, 0.5, 0.75, 1.0]
    contrast, counts = [], []
    for s in grid:
        out = episode("fog", s, seed=3).apply(*SCENE)
        contrast.append(luminance_std(out.rgb))
        counts.append(len(out.points))
    assert contrast[0] == luminance_std(SCENE[0])
    assert counts[0] == len(SCENE[2])
    assert all(np.diff(contrast) < 0), contrast
    assert all(np.diff(counts) < 0), counts
    assert contrast[-1] < 0.5 * contrast[0]
    assert counts[-1] < 0.5 * counts[0]


def test_koschmieder_closed_form_at_known_depths():
    s = 0.6
    beta = s * KOSCHMIEDER_LN_CONTRAST / FOG_VISIBILITY_AT_FULL_SEVERITY_M
    assert fog_extinction_per_m(s) == pytest.approx(beta)
    rgb = np.array([[[10, 120, 250], [0, 0, 0], [255, 255, 255]]], dtype=np.uint8)
    visibility = FOG_VISIBILITY_AT_FULL_SEVERITY_M / s
    depth = np.array([[25.0, visibility, visibility]], dtype=np.float32)
    out = fog_camera(rgb, depth, s).astype(np.float64)
    t = math.exp(-beta * 25.0)
    expected = rgb[0, 0] * t + FOG_AIRLIGHT_DN * (1.0 - t)
    np.testing.assert_allclose(out[0, 0], expected, atol=0.51)
    # At the meteorological visibility, black against white keeps 2 % contrast.
    np.testing.assert_allclose(out[0, 2] - out[0, 1], 0.02 * 255.0, atol=1.01)


def test_fog_turns_sky_to_airlight():
    out = fog_camera(SCENE[0], SCENE[1], 1.0)
    sky = SCENE[1] == SKY_M
    np.testing.assert_array_equal(out[sky], FOG_AIRLIGHT_DN)


def test_fog_lidar_keep_rate_intensity_and_clutter():
    n, r, s = 40_000, 10.0, 0.5
    points = np.zeros((n, 4), dtype=np.float32)
    points[:, 0], points[:, 3] = r, 0.8
    scan = make_scan(points, np.zeros(n, np.int16), np.arange(n, dtype=np.int32))
    out = fog_lidar(scan, s, np.random.default_rng(0))
    transmission = math.exp(-2.0 * fog_extinction_per_m(s) * r)
    kept = ~out.spurious
    rate = kept.sum() / n
    assert abs(rate - transmission) < 4.0 * math.sqrt(transmission * (1 - transmission) / n)
    np.testing.assert_allclose(out.points[kept, 3], 0.8 * transmission, rtol=1e-5)
    np.testing.assert_array_equal(out.points[kept, :3], points[out.vehicle_id[kept], :3])
    # Backscatter: on the same ray, nearer than the lost return, no object id.
    clutter = out.points[out.spurious]
    assert len(clutter) > 0
    assert (out.vehicle_id[out.spurious] == SPURIOUS_VEHICLE_ID).all()
    assert (clutter[:, 0] >= 1.0).all() and (clutter[:, 0] <= r).all()
    np.testing.assert_array_equal(clutter[:, 1:3], 0.0)
    assert abs(len(clutter) / (n - kept.sum()) - 0.1) < 0.02


# --- identity and contracts ----------------------------------------------------


@pytest.mark.parametrize("severity", [0.0, 0.5, 1.0])
def test_clear_is_identity(severity):
    out = episode("clear", severity, seed=1).apply(*SCENE)
    np.testing.assert_array_equal(out.rgb, SCENE[0])
    np.testing.assert_array_equal(out.points, SCENE[2])
    np.testing.assert_array_equal(out.beam, SCENE[3])
    np.testing.assert_array_equal(out.vehicle_id, SCENE[4])
    assert not np.shares_memory(out.rgb, SCENE[0])
    assert not np.shares_memory(out.points, SCENE[2])


@pytest.mark.parametrize("preset", PRESET_NAMES)
def test_severity_zero_is_bitwise_identity(preset):
    for seed in range(6):  # both camera-failure and both dropout modes occur
        deg = episode(preset, 0.0, seed)
        for _ in range(2):
            out = deg.apply(*SCENE)
            assert out.rgb.tobytes() == SCENE[0].tobytes()
            assert out.points.tobytes() == SCENE[2].tobytes()
            assert out.vehicle_id.tobytes() == SCENE[4].tobytes()
            assert not out.spurious.any()


@pytest.mark.parametrize("preset", PRESET_NAMES)
@pytest.mark.parametrize("severity", [0.3, 1.0])
def test_every_preset_keeps_dtype_and_shape_contracts(preset, severity):
    deg = episode(preset, severity, seed=2)
    for _ in range(2):
        out = deg.apply(*SCENE)
        assert out.rgb.dtype == np.uint8 and out.rgb.shape == (H, W, 3)
        n = len(out.points)
        assert out.points.dtype == np.float32 and out.points.shape == (n, 4)
        assert np.isfinite(out.points).all()
        assert ((out.points[:, 3] >= 0) & (out.points[:, 3] <= 1)).all()
        assert out.beam.dtype == np.int16 and out.beam.shape == (n,)
        assert out.vehicle_id.dtype == np.int32 and out.vehicle_id.shape == (n,)
        assert out.spurious.dtype == bool and out.spurious.shape == (n,)
        assert (out.vehicle_id[out.spurious] == SPURIOUS_VEHICLE_ID).all()
        assert out.severity == severity and out.preset in WEATHER_PRESETS


@pytest.mark.parametrize("preset", PRESET_NAMES)
def test_inputs_are_never_modified(preset):
    scene = make_scene(seed=5, n_points=3000)
    copies = [a.copy() for a in scene]
    for seed in range(4):
        deg = episode(preset, 1.0, seed)
        deg.apply(*scene)
        out = deg.apply(*scene)
        out.rgb[...] = 7  # must not reach the held frame nor the inputs
        out.points[...] = 7
        deg.apply(*scene)
    for original, after in zip(copies, scene, strict=True):
        np.testing.assert_array_equal(original, after)


# --- faults --------------------------------------------------------------------


def test_camera_failure_blackout_and_frozen():
    seed = seed_with_mode("camera_failure", "camera_failure_mode", "blackout")
    out = episode("camera_failure", 1.0, seed).apply(*SCENE)
    assert not out.rgb.any()
    np.testing.assert_array_equal(out.points, SCENE[2])

    seed = seed_with_mode("camera_failure", "camera_failure_mode", "frozen")
    deg = episode("camera_failure", 1.0, seed)
    first = deg.apply(*SCENE).rgb
    np.testing.assert_array_equal(first, SCENE[0])
    first[...] = 0  # the caller's copy: the held frame must not change with it
    second = deg.apply(*make_scene(seed=9)).rgb
    third = deg.apply(*make_scene(seed=10)).rgb
    np.testing.assert_array_equal(second, SCENE[0])
    np.testing.assert_array_equal(third, SCENE[0])


def test_camera_failure_rate_follows_severity():
    seed = seed_with_mode("camera_failure", "camera_failure_mode", "blackout")
    deg = episode("camera_failure", 0.3, seed)
    small = make_scene(n_points=10)
    black = [not deg.apply(*small).rgb.any() for _ in range(1000)]
    assert abs(np.mean(black) - 0.3) < 4.0 * math.sqrt(0.3 * 0.7 / 1000)


def test_lidar_dropout_removes_whole_rings():
    seed = seed_with_mode("lidar_dropout", "lidar_dropout_mode", "rings")
    out = episode("lidar_dropout", 0.5, seed).apply(*SCENE)
    np.testing.assert_array_equal(out.rgb, SCENE[0])
    beam = SCENE[3]
    kept_rings = set(out.beam.tolist())
    # A ring is kept whole or lost whole: kept rows are exactly the inputs on kept rings.
    np.testing.assert_array_equal(np.sort(out.vehicle_id), np.flatnonzero(np.isin(beam, out.beam)))
    lost = N_BEAMS - len(kept_rings)
    assert abs(lost - 0.5 * N_BEAMS) < 4.0 * math.sqrt(0.25 * N_BEAMS)


def test_ring_dropout_nests_with_severity():
    scan = make_scan(*SCENE[2:])
    uniforms = np.random.default_rng(0).random(N_BEAMS)
    rings = [set(lidar_ring_dropout(scan, s, uniforms).beam.tolist()) for s in (0.2, 0.5, 0.8)]
    assert rings[0] > rings[1] > rings[2]
    assert lidar_ring_dropout(scan, 1.0, uniforms).points.shape == (0, 4)


def test_lidar_dropout_removes_an_azimuth_sector():
    seed = seed_with_mode("lidar_dropout", "lidar_dropout_mode", "sector")
    deg = episode("lidar_dropout", 0.25, seed)
    out = deg.apply(*SCENE)
    points = SCENE[2]
    azimuth = np.arctan2(points[:, 1], points[:, 0])
    offset = np.angle(np.exp(1j * (azimuth - deg.sector_centre_rad)))
    inside = np.abs(offset) <= 0.25 * np.pi
    np.testing.assert_array_equal(np.sort(out.vehicle_id), np.flatnonzero(~inside))
    assert abs(inside.mean() - 0.25) < 0.02
    scan = make_scan(*SCENE[2:])
    assert len(lidar_sector_dropout(scan, 1.0, 0.3).points) == 0


# --- night and rain ---------------------------------------------------------------


def test_night_darkens_and_noise_grows_with_severity():
    grey = np.full((64, 64, 3), 128, dtype=np.uint8)
    means, stds = [], []
    for s in (0.25, 0.5, 1.0):
        out = night_camera(grey, s, np.random.default_rng(0)).astype(np.float64)
        means.append(out.mean())
        stds.append(out.std())
    assert all(np.diff(means) < 0) and means[0] < 128
    assert all(np.diff(stds) > 0) and stds[0] > 1.0


def test_rain_lidar_dropout_rate():
    scan = make_scan(*SCENE[2:])
    out = rain_lidar(scan, 1.0, np.random.default_rng(0))
    n = len(scan.points)
    assert abs(len(out.points) / n - (1 - RAIN_LIDAR_DROPOUT)) < 4.0 * math.sqrt(0.21 / n)
    assert not out.spurious.any()


def test_rain_draws_streaks_and_noise():
    black = np.zeros((H, W, 3), dtype=np.uint8)
    out = episode("rain", 1.0, seed=0).apply(black, SCENE[1], *SCENE[2:])
    streaks = out.rgb.mean(axis=2) > 100  # haze alone lifts black to ~30
    assert 0.005 < streaks.mean() < 0.2


def test_noisy_tone_map_has_the_table_mean_and_std():
    flat = np.full((100, 100, 3), 100, dtype=np.uint8)
    levels = np.arange(256, dtype=np.float32)
    table = tone_noise_table(levels * 0.5 + 20.0, np.full(256, 8.0, np.float32))
    out = noisy_tone_map(flat, table, np.random.default_rng(0)).astype(np.float64)
    assert abs(out.mean() - 70.0) < 0.1
    assert abs(out.std() - 8.0) < 0.1


def test_unit_noise_moments():
    noise = unit_noise(np.random.default_rng(0), (200_000,))
    assert noise.dtype == np.float32
    assert abs(noise.mean()) < 0.01 and abs(noise.std() - 1.0) < 0.01
    assert np.abs(noise).max() < 2.45


# --- mix ------------------------------------------------------------------------


def test_mix_draws_presets_with_expected_frequencies():
    n = 3000
    draws = [
        Degradation(DegradationConfig("mix")).reset(np.random.default_rng(s)) for s in range(n)
    ]
    counts = np.array([draws.count(p) for p in WEATHER_PRESETS])
    p = 1.0 / len(WEATHER_PRESETS)
    assert (np.abs(counts - n * p) < 4.0 * math.sqrt(n * p * (1 - p))).all(), counts


def test_mix_weights_are_respected():
    weights = (0.0, 3.0, 0.0, 0.0, 0.0, 1.0)
    rng = np.random.default_rng(0)
    draws = [draw_mix_preset(rng, weights) for _ in range(2000)]
    assert set(draws) == {"fog", "lidar_dropout"}
    assert abs(draws.count("fog") / 2000 - 0.75) < 4.0 * math.sqrt(0.75 * 0.25 / 2000)


def test_mix_keeps_one_preset_per_episode():
    small = make_scene(n_points=100)
    seen = set()
    for seed in range(20):
        deg = Degradation(DegradationConfig("mix", severity=0.5))
        drawn = deg.reset(np.random.default_rng(seed))
        presets = {deg.apply(*small, t_s=0.1 * k).preset for k in range(5)}
        assert presets == {drawn}
        seen.add(drawn)
    assert len(seen) > 1


# --- determinism ------------------------------------------------------------------


@pytest.mark.parametrize("preset", ["fog", "night", "rain", "camera_failure", "lidar_dropout"])
def test_same_seed_same_bytes(preset):
    a, b = episode(preset, 0.7, seed=11), episode(preset, 0.7, seed=11)
    for _ in range(3):
        out_a, out_b = a.apply(*SCENE), b.apply(*SCENE)
        assert out_a.rgb.tobytes() == out_b.rgb.tobytes()
        assert out_a.points.tobytes() == out_b.points.tobytes()
        assert out_a.beam.tobytes() == out_b.beam.tobytes()


@pytest.mark.parametrize("preset", ["night", "rain"])
def test_different_seed_different_noise(preset):
    out_a = episode(preset, 0.7, seed=1).apply(*SCENE)
    out_b = episode(preset, 0.7, seed=2).apply(*SCENE)
    assert out_a.rgb.tobytes() != out_b.rgb.tobytes()
    assert out_a.points.tobytes() != out_b.points.tobytes()


def test_different_seed_different_fog_returns():
    out_a = episode("fog", 0.5, seed=1).apply(*SCENE)
    out_b = episode("fog", 0.5, seed=2).apply(*SCENE)
    assert out_a.rgb.tobytes() == out_b.rgb.tobytes()  # Koschmieder is deterministic
    assert out_a.points.tobytes() != out_b.points.tobytes()


def test_reset_takes_one_draw_from_the_callers_generator():
    rng, reference = np.random.default_rng(4), np.random.default_rng(4)
    episode_obj = Degradation(DegradationConfig("rain", severity=1.0))
    episode_obj.reset(rng)
    episode_obj.apply(*SCENE)
    reference.integers(0, 2**63 - 1)
    assert rng.random() == reference.random()


# --- schedules --------------------------------------------------------------------


def test_schedules_hit_their_endpoints():
    ramp = SeveritySchedule("ramp", start=0.2, end=0.9, duration_s=10.0)
    assert ramp.severity_at(0.0) == 0.2
    assert ramp.severity_at(5.0) == pytest.approx(0.55)
    assert ramp.severity_at(10.0) == pytest.approx(0.9)
    assert ramp.severity_at(100.0) == pytest.approx(0.9)
    step = SeveritySchedule("step", start=0.0, end=1.0, duration_s=3.0)
    assert step.severity_at(2.999) == 0.0 and step.severity_at(3.0) == 1.0
    sine = SeveritySchedule("sine", start=0.1, end=0.7, period_s=8.0)
    assert sine.severity_at(0.0) == pytest.approx(0.1)
    assert sine.severity_at(4.0) == pytest.approx(0.7)
    assert sine.severity_at(8.0) == pytest.approx(0.1)
    assert SeveritySchedule("constant", start=0.4).severity_at(50.0) == 0.4


def test_schedule_drives_the_episode_severity():
    config = DegradationConfig("fog", schedule=SeveritySchedule("ramp", 0.0, 1.0, duration_s=2.0))
    deg = Degradation(config)
    deg.reset(np.random.default_rng(0))
    severities = [deg.apply(*SCENE, t_s=t).severity for t in (0.0, 1.0, 2.0)]
    assert severities == [0.0, 0.5, 1.0]


@settings(max_examples=200, deadline=None)
@given(
    kind=st.sampled_from(["constant", "ramp", "step", "sine"]),
    start=st.floats(0.0, 1.0),
    end=st.floats(0.0, 1.0),
    duration_s=st.floats(1e-3, 1e3),
    period_s=st.floats(1e-3, 1e3),
    t_s=st.floats(0.0, 1e6),
)
def test_schedule_stays_between_its_endpoints(kind, start, end, duration_s, period_s, t_s):
    schedule = SeveritySchedule(kind, start, end, duration_s, period_s)
    value = schedule.severity_at(t_s)
    assert 0.0 <= value <= 1.0
    low, high = (start, start) if kind == "constant" else (min(start, end), max(start, end))
    assert low - 1e-12 <= value <= high + 1e-12


# --- bad input --------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"preset": "snow"}, "preset"),
        ({"severity": 1.5}, "severity"),
        ({"severity": -0.1}, "severity"),
        ({"severity": float("nan")}, "severity"),
        ({"severity": 0.5, "schedule": SeveritySchedule()}, "schedule"),
        ({"mix_weights": (1.0, 1.0)}, "mix_weights"),
        ({"mix_weights": (0.0,) * 6}, "mix_weights"),
        ({"mix_weights": (1.0, -1.0, 1.0, 1.0, 1.0, 1.0)}, "mix_weights"),
        ({"mix_weights": (1.0, 1.0, 1.0, 1.0, 1.0, float("nan"))}, "mix_weights"),
        ({"mix_weights": (True,) * 6}, "mix_weights"),
        ({"mix_weights": "111111"}, "mix_weights"),
    ],
)
def test_bad_config_raises_naming_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        DegradationConfig(**kwargs)


def test_unknown_preset_lists_the_allowed_names():
    with pytest.raises(ValueError) as info:
        DegradationConfig(preset="snow")
    for name in PRESET_NAMES:
        assert name in str(info.value)
    with pytest.raises(ValueError, match=r"severity must lie in \[0, 1\]"):
        DegradationConfig(severity=2.0)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"kind": "zigzag"}, "kind"),
        ({"start": 1.2}, "start"),
        ({"end": -0.5}, "end"),
        ({"duration_s": 0.0}, "duration_s"),
        ({"period_s": float("inf")}, "period_s"),
    ],
)
def test_bad_schedule_raises_naming_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        SeveritySchedule(**kwargs)


def test_bad_arrays_raise_naming_the_field():
    rgb, depth, points, beam, ids = make_scene(n_points=50)
    deg = episode("fog", 0.5, seed=0)
    cases = [
        ((rgb.astype(np.float32), depth, points, beam, ids), "rgb"),
        ((rgb, depth[:, :-1], points, beam, ids), "depth_m"),
        ((rgb, -depth, points, beam, ids), "depth_m"),
        ((rgb, depth, points[:, :3], beam, ids), "points"),
        ((rgb, depth, np.full_like(points, np.nan), beam, ids), "points"),
        ((rgb, depth, points, beam[:-1], ids), "beam"),
        ((rgb, depth, points, beam.astype(np.float32), ids), "beam"),
        ((rgb, depth, points, beam, ids[:-1]), "vehicle_id"),
    ]
    for args, field in cases:
        with pytest.raises(ValueError, match=field):
            deg.apply(*args)
    for t_s in (-1.0, float("nan")):
        with pytest.raises(ValueError, match="t_s"):
            deg.apply(rgb, depth, points, beam, ids, t_s=t_s)
    with pytest.raises(ValueError, match="severity"):
        fog_camera(rgb, depth, 1.5)


def test_apply_before_reset_raises():
    with pytest.raises(RuntimeError, match="reset"):
        Degradation(DegradationConfig("fog", severity=0.5)).apply(*make_scene(n_points=5))
