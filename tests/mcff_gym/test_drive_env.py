"""MCFFDrive-v0 as a Gymnasium env: checkers, determinism, presets, vector envs, lifetime."""

from __future__ import annotations

import importlib.util
import sys
import warnings
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pybullet
import pytest

import detector.io.checkpoint
import mcff_gym
from detector.io.checkpoint import CheckpointError
from mcff_gym.drive_config import DriveConfig
from mcff_gym.drive_env import TIMING_STAGES, MCFFDriveEnv
from mcff_gym.observation import UNCERTAINTY_FEATURES
from mcff_gym.sensing.camera import CameraConfig, CameraImage
from mcff_gym.sensing.degradation import PRESET_NAMES
from mcff_gym.sensing.lidar import LidarConfig
from mcff_gym.sensing.sensors import Capture

SMALL: dict[str, Any] = {
    "vehicles_count": 5,
    "camera": CameraConfig(width_px=208, height_px=64),
    "lidar": LidarConfig(beams=16, azimuth_steps=100),
}
ROOT = Path(__file__).resolve().parents[2]


def load_soak():
    spec = importlib.util.spec_from_file_location("soak", ROOT / "bench" / "soak.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["soak"] = module
    spec.loader.exec_module(module)
    return module


def _capture(env: MCFFDriveEnv) -> Capture:
    assert env.last_capture is not None, "reset() captures a frame"
    return env.last_capture


def _camera(env: MCFFDriveEnv) -> CameraImage:
    camera = _capture(env).camera
    assert camera is not None
    return camera


def rollout(env: gym.Env, seed: int, actions: list[int]) -> list[dict[str, np.ndarray]]:
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for action in actions:
        obs, _, terminated, truncated, _ = env.step(action)
        out.append(obs)
        if terminated or truncated:
            break
    return out


def test_registration_matches_the_config() -> None:
    for env_id, mode in mcff_gym.ENV_IDS.items():
        spec = gym.spec(env_id)
        assert spec.entry_point == "mcff_gym.drive_env:MCFFDriveEnv"
        assert spec.kwargs["perception"] == mode
        # The env truncates itself, so the episode follows the options given to gym.make.
        assert spec.max_episode_steps is None
    assert DriveConfig().max_episode_steps == 40


@pytest.mark.parametrize(
    ("options", "steps"),
    [({}, 40), ({"duration_s": 3.0}, 3), ({"policy_frequency_hz": 5, "duration_s": 10.0}, 50)],
)
def test_an_episode_lasts_duration_s_at_any_decision_rate(
    options: dict[str, float], steps: int
) -> None:
    # Alone on the road the ego cannot crash, so only the clock ends the episode.
    env = gym.make("MCFFDriveOracle-v0", **{**SMALL, "vehicles_count": 0, **options})
    try:
        env.reset(seed=3)
        truncated_at = None
        for step in range(1, 80):
            _, _, terminated, truncated, info = env.step(1)  # IDLE
            assert not terminated
            if truncated:
                truncated_at = step
                break
        assert truncated_at == steps
        assert info["time_s"] == pytest.approx(
            steps / env.get_wrapper_attr("config").policy_frequency_hz
        )
    finally:
        env.close()


def test_gymnasium_and_sb3_env_checkers_pass_without_warnings() -> None:
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = gym.make("MCFFDriveOracle-v0", **SMALL).unwrapped
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            check_env(env)
            sb3_check_env(env, warn=True)
        messages = [str(w.message) for w in caught]
        # SB3's advice for the contract's (K, 14) object set: use a custom features
        # extractor, which agents/ provides. It is about the policy, not a fault of the env.
        advice = [m for m in messages if "unconventional shape" in m and "objects" in m]
        assert len(advice) <= 1
        assert [m for m in messages if m not in advice] == []
    finally:
        env.close()


def test_same_seed_and_actions_give_bitwise_identical_observations(untrained_checkpoint) -> None:
    actions = [3, 1, 0, 4, 2]
    cases: tuple[dict[str, Any], ...] = (
        {"perception": "oracle"},
        {"detector_checkpoint": str(untrained_checkpoint)},
    )
    for kwargs in cases:
        env = gym.make("MCFFDrive-v0", **SMALL, weather="mix", **kwargs)
        try:
            first = rollout(env, 7, actions)
            rollout(env, 8, actions[:2])  # another episode in between
            second = rollout(env, 7, actions)
        finally:
            env.close()
        assert len(first) == len(second)
        for a, b in zip(first, second, strict=True):
            for key in a:
                assert a[key].tobytes() == b[key].tobytes(), key
        assert any(not np.array_equal(a["ego"], first[0]["ego"]) for a in first[1:])


def test_step_info_fresh_arrays_and_episode_end() -> None:
    env = MCFFDriveEnv(perception="oracle", duration_s=3.0, **SMALL)
    try:
        obs0, info0 = env.reset(seed=2)
        obs1, reward, terminated, truncated, info = env.step(1)
        for key in obs0:
            assert not np.shares_memory(obs0[key], obs1[key]), key
        assert not np.shares_memory(info0["gt_boxes"], info["gt_boxes"])
        assert info["gt_boxes"].shape == (SMALL["vehicles_count"], 7)
        assert set(TIMING_STAGES) <= set(info["timings_ms"]) and "total" in info["timings_ms"]
        assert info["cost"] in (0.0, 1.0) and info["speed_mps"] > 0 and info["progress_m"] > 0
        assert info["weather"] == "clear" and 0.0 <= info["severity"] <= 1.0
        assert "lidar_points" not in info  # the pixel-free oracle simulates no LiDAR
        if info["gt_count"]:
            assert info["coverage"] == 1.0  # oracle boxes are the ground truth
        done = terminated
        for _ in range(5):
            if done or truncated:
                break
            _, _, done, truncated, info = env.step(1)
        assert done or (truncated and info["time_s"] == pytest.approx(3.0))
    finally:
        env.close()


def test_a_stalled_car_ahead_is_ground_truth_and_an_obstacle_to_the_ego() -> None:
    small = {k: v for k, v in SMALL.items() if k != "vehicles_count"}
    env = gym.make(
        "MCFFDriveOracle-v0",
        lanes_count=1,
        vehicles_count=0,
        stalled_vehicles=1,
        stalled_distance_m=(80.0, 80.0),
        **small,
    )
    try:
        _, info = env.reset(seed=0)
        # The one other vehicle, at rest 80 m straight ahead (centre, ego frame).
        assert info["gt_boxes"].shape == (1, 7) and info["gt_count"] == 1
        np.testing.assert_allclose(info["gt_boxes"][0, :2], [80.0, 0.0], atol=1e-9)
        gaps = [80.0]
        for _ in range(10):
            _, _, terminated, truncated, info = env.step(1)  # IDLE at 25 m/s
            if terminated or truncated:
                break
            gaps.append(float(info["gt_boxes"][0, 0]))
        # It closes at the ego's speed, 25 m a decision, and the ego runs into it.
        np.testing.assert_allclose(np.diff(gaps), -25.0, atol=1e-6)
        assert terminated and info["crashed"]
    finally:
        env.close()


def test_bad_input_raises_clear_errors() -> None:
    with pytest.raises(TypeError, match="vehicle_count"):
        gym.make("MCFFDriveOracle-v0", vehicle_count=3)
    with pytest.raises(ValueError, match="max_objects"):
        gym.make("MCFFDriveOracle-v0", max_objects=0)
    with pytest.raises(ValueError, match="weather"):
        MCFFDriveEnv(perception="oracle", weather="snow")
    with pytest.raises(ValueError, match="DriveConfig.road_renderer"):
        MCFFDriveEnv(perception="oracle", road_renderer="opengl")
    assert DriveConfig(road_renderer="tinyrenderer").scene.road_renderer == "tinyrenderer"
    for speeds in (25.0, [30.0, 20.0]):
        with pytest.raises(ValueError, match="target_speeds_mps"):
            gym.make("MCFFDriveOracle-v0", target_speeds_mps=speeds)
    # A list from JSON or the CLI is taken and stored as a tuple of floats.
    listed = DriveConfig(target_speeds_mps=[10, 20, 30])  # type: ignore[arg-type]
    assert listed.target_speeds_mps == (10.0, 20.0, 30.0)
    env = MCFFDriveEnv(perception="oracle", **SMALL)
    try:
        env.reset(seed=0)
        for bad in (5, -1, 1.5, "IDLE"):
            with pytest.raises(ValueError, match="action"):
                env.step(bad)
    finally:
        env.close()
    env.close()  # twice is safe
    with pytest.raises(RuntimeError, match="closed"):
        env.reset()
    cont = MCFFDriveEnv(perception="oracle", action_type="continuous", **SMALL)
    try:
        cont.reset(seed=0)
        cont.step(np.array([0.5, 0.0], dtype=np.float32))
        with pytest.raises(ValueError, match="action"):
            cont.step(np.array([2.0, 0.0], dtype=np.float32))
    finally:
        cont.close()


def test_weather_mix_weights_set_the_presets_drawn_and_nothing_else() -> None:
    only_dropout = (0.0, 0.0, 0.0, 0.0, 0.0, 1.0)
    two = [1, 0, 0, 0, 0, 1]  # a list, as JSON and the CLI give it
    listed = DriveConfig(weather="mix", weather_mix_weights=two)  # type: ignore[arg-type]
    assert listed.weather_mix_weights == (1.0, 0.0, 0.0, 0.0, 0.0, 1.0)
    drawn: dict[str, list[str]] = {}
    traffic: dict[str, list[bytes]] = {}
    for name, weights in (("uniform", None), ("dropout", only_dropout), ("two", two)):
        kwargs: dict[str, Any] = {} if weights is None else {"weather_mix_weights": weights}
        env = MCFFDriveEnv(perception="oracle", weather="mix", **SMALL, **kwargs)
        try:
            runs = [env.reset(seed=seed) for seed in range(30)]
        finally:
            env.close()
        drawn[name] = [info["weather"] for _, info in runs]
        traffic[name] = [obs["ego"].tobytes() + info["gt_boxes"].tobytes() for obs, info in runs]
    assert set(drawn["dropout"]) == {"lidar_dropout"}
    assert set(drawn["two"]) == {"clear", "lidar_dropout"}
    assert len(set(drawn["uniform"])) >= 4
    # The weights change the preset drawn, not the traffic of the episode.
    assert traffic["uniform"] == traffic["dropout"] == traffic["two"]


def test_bad_weather_mix_weights_are_refused_naming_the_field() -> None:
    bad: tuple[Any, ...] = (
        (1.0,) * 5,
        (1.0, 1.0, 1.0, 1.0, 1.0, -1.0),
        (0.0,) * 6,
        (1.0, 1.0, 1.0, 1.0, 1.0, float("nan")),
        (1.0, 1.0, 1.0, 1.0, 1.0, float("inf")),
        (True,) * 6,
        "uniform",
    )
    for weights in bad:
        with pytest.raises(ValueError, match="DriveConfig.weather_mix_weights"):
            DriveConfig(weather="mix", weather_mix_weights=weights)
    # Weights without the mix would be ignored, so they are refused instead.
    with pytest.raises(ValueError, match="applies only to weather='mix'"):
        DriveConfig(weather="fog", weather_mix_weights=(0.0, 1.0, 0.0, 0.0, 0.0, 0.0))
    assert DriveConfig(weather="fog", weather_mix_weights=[1] * 6).weather == "fog"  # type: ignore[arg-type]


@pytest.mark.parametrize("perception", ["oracle", "mcff", "blind"])
def test_every_preset_gives_finite_observations_inside_the_space(
    perception: str, untrained_checkpoint
) -> None:
    kwargs: dict[str, Any] = (
        {} if perception == "oracle" else {"detector_checkpoint": str(untrained_checkpoint)}
    )
    presets = PRESET_NAMES if perception != "blind" else ("camera_failure",)
    for preset in presets:
        env = MCFFDriveEnv(perception=perception, weather=preset, severity=1.0, **SMALL, **kwargs)
        try:
            obs, info = env.reset(seed=3)
            if perception != "oracle":
                # Either dropout mode loses the whole sweep at severity 1; other presets keep some.
                lost = preset == "lidar_dropout"
                assert (info["lidar_points"] == 0) == lost, (preset, info["lidar_points"])
            for _ in range(2):
                assert env.observation_space.contains(obs), preset
                assert all(np.isfinite(v).all() for v in obs.values()), preset
                if perception == "blind":
                    assert not obs["objects"][:, list(UNCERTAINTY_FEATURES)].any()
                if perception == "oracle":
                    assert not obs["objects"][:, list(UNCERTAINTY_FEATURES[:4])].any()
                obs, *_ = env.step(1)
        finally:
            env.close()


def test_online_calibration_reports_running_coverage() -> None:
    env = MCFFDriveEnv(perception="oracle", online_calibration=True, **SMALL)
    try:
        env.reset(seed=4)
        for _ in range(3):
            *_, info = env.step(1)
        if "coverage" in info:
            assert info["running_coverage"] == 1.0
        # Absent during the warm-up, then ACI's working miscoverage.
        assert "aci_alpha_t" not in info or 0.0 < info["aci_alpha_t"] < 1.0
    finally:
        env.close()


def test_raw_sensors_are_included_on_request() -> None:
    env = MCFFDriveEnv(perception="oracle", include_raw_sensors=True, **SMALL)
    try:
        obs, info = env.reset(seed=5)
        assert obs["rgb"].shape == (64, 208, 3) and obs["rgb"].dtype == np.uint8
        assert obs["lidar"].shape == (1600, 4) and 0 < obs["lidar_count"][0] <= 1600
        assert min(info["lidar_points"], 1600) == obs["lidar_count"][0]  # raw sensors: a LiDAR
        assert not obs["lidar"][obs["lidar_count"][0] :].any()
        assert env.observation_space.contains(obs)
    finally:
        env.close()


def test_oracle_labels_from_geometry_unless_pixels_are_asked_for() -> None:
    # Default camera: the renderer's far plane and image size as shipped.
    rng = np.random.default_rng(3)
    actions = [int(a) for a in rng.integers(0, 5, size=40)]
    pixel_free = MCFFDriveEnv(perception="oracle", render_mode="rgb_array")
    rendered = MCFFDriveEnv(perception="oracle", include_raw_sensors=True)
    try:
        same = steps = 0
        for seed in (0, 1):
            pixel_free.reset(seed=seed)
            rendered.reset(seed=seed)
            assert _capture(pixel_free).camera is None
            assert _capture(pixel_free).frame.image.shape == (0, 0, 3)
            assert _capture(rendered).camera is not None
            for action in actions:
                a, _, done_a, trunc_a, info_a = pixel_free.step(action)
                b, _, done_b, trunc_b, info_b = rendered.step(action)
                assert (done_a, trunc_a) == (done_b, trunc_b)  # same traffic either way
                assert info_a["timings_ms"]["camera"] == 0.0
                steps += 1
                same += all(np.array_equal(a[k], b[k]) for k in a)
                if done_a or trunc_a:
                    break
            # render() draws this step's camera on demand, the same as the rendering env's.
            frame = pixel_free.render()
            assert frame is not None and frame.ndim == 3 and frame.dtype == np.uint8
            np.testing.assert_array_equal(_camera(pixel_free).rgb, _camera(rendered).rgb)
        # The geometric id mask and pybullet's agree to the pixel but for cars
        # straddling the far plane: nearly every observation is identical.
        assert same >= 0.9 * steps, (same, steps)
    finally:
        pixel_free.close()
        rendered.close()


def test_missing_default_checkpoint_fails_at_construction_without_leaks(
    tmp_path, monkeypatch
) -> None:
    missing = tmp_path / "mcff_default.pt"
    monkeypatch.setattr(detector.io.checkpoint, "default_checkpoint_path", lambda: missing)
    soak = load_soak()
    before = soak.open_pybullet_clients()
    with pytest.raises(CheckpointError, match=str(missing)):
        gym.make("MCFFDrive-v0")
    assert soak.open_pybullet_clients() == before


def test_short_soak_and_reset_close_cycles_leak_nothing() -> None:
    soak = load_soak()
    result = soak.SoakResult()
    kwargs = {"perception": "oracle", **SMALL}
    soak.soak_steps(3 * len(PRESET_NAMES), result, kwargs)
    soak.reset_close_cycles(20, result, kwargs)
    assert result.ok, result.to_dict()
    assert result.steps == 3 * len(PRESET_NAMES) and result.cycles == 20
    assert pybullet.getConnectionInfo(physicsClientId=0)["isConnected"] in (0, 1)


def test_subprocess_vector_env_with_the_string_id() -> None:
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import SubprocVecEnv

    vec = make_vec_env(
        "mcff_gym:MCFFDriveOracle-v0",
        n_envs=2,
        seed=0,
        vec_env_cls=SubprocVecEnv,
        env_kwargs={"vehicles_count": 3, **SMALL},
    )
    try:
        obs = vec.reset()
        assert isinstance(obs, dict)
        assert obs["objects"].shape == (2, 10, 14)
        obs, rewards, dones, infos = vec.step(np.array([1, 3]))
        assert rewards.shape == (2,) and np.all(np.isfinite(rewards))
        assert all("cost" in info for info in infos)
    finally:
        vec.close()


def test_gymnasium_async_vector_env_with_the_string_id() -> None:
    from gymnasium.vector import AsyncVectorEnv

    def make() -> gym.Env:
        return gym.make("mcff_gym:MCFFDriveOracle-v0", **SMALL)

    vec = AsyncVectorEnv([make, make])
    try:
        obs, _ = vec.reset(seed=[0, 1])
        assert isinstance(obs, dict)
        assert obs["objects"].shape == (2, 10, 14)
        obs, rewards, terminated, truncated, infos = vec.step(np.array([1, 3]))
        assert rewards.shape == (2,) and np.all(np.isfinite(rewards))
        assert vec.observation_space.contains(obs)
        assert "cost" in infos
    finally:
        vec.close()
    vec.close()  # twice is safe


def test_dummy_vector_env_workers_own_their_clients() -> None:
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv

    vec = make_vec_env(
        "MCFFDriveOracle-v0",
        n_envs=2,
        seed=0,
        vec_env_cls=DummyVecEnv,
        env_kwargs={"vehicles_count": 3, **SMALL},
    )
    try:
        assert isinstance(vec, DummyVecEnv)
        suites = [getattr(env.unwrapped, "sensors", None) for env in vec.envs]
        clients = {suite.scene.client_id for suite in suites if suite is not None}
        assert len(clients) == 2
        vec.reset()
        _, rewards, _, infos = vec.step(np.array([1, 1]))
        assert rewards.shape == (2,) and all("cost" in info for info in infos)
    finally:
        vec.close()
    assert all(pybullet.getConnectionInfo(physicsClientId=c)["isConnected"] == 0 for c in clients)


def _stackable(value: Any) -> bool:
    """What Gymnasium's vector envs stack without trouble: no None, no ragged arrays."""
    return value is not None


def test_info_holds_fixed_shapes_and_no_none(untrained_checkpoint) -> None:
    # Gymnasium's vector envs type each info key by the first env's value: a (G, 7)
    # array with G varying, or None beside a float, cannot be stacked.
    from mcff_gym.observation import boxes_camera_to_ego

    shapes: dict[str, set[tuple[int, ...]]] = {}
    for kwargs in (
        {"perception": "oracle"},
        {"detector_checkpoint": str(untrained_checkpoint), "online_calibration": True},
    ):
        env = MCFFDriveEnv(**SMALL, **kwargs)
        try:
            for seed in (0, 1, 2):
                _, info = env.reset(seed=seed)
                infos = [info] + [env.step(1)[-1] for _ in range(2)]
                for info in infos:
                    assert all(_stackable(v) for v in info.values()), info
                    for key, value in info.items():
                        if isinstance(value, np.ndarray):
                            shapes.setdefault(key, set()).add(value.shape)
                info, capture = infos[-1], _capture(env)
                count = info["gt_count"]
                assert 0 <= count <= SMALL["vehicles_count"]
                expected = boxes_camera_to_ego(
                    capture.truth.labels.boxes, capture.frame.calib, env.config.rig
                )
                np.testing.assert_array_equal(info["gt_boxes"][:count], expected)
                assert np.all(info["gt_boxes"][count:] == 0.0)
        finally:
            env.close()
    assert shapes == {"gt_boxes": {(SMALL["vehicles_count"], 7)}}, shapes


def test_make_reset_step_close_cycles_of_the_detector_env_do_not_grow_memory() -> None:
    # Each env used to trace the detector's networks anew, and TorchScript kept
    # about 12 MiB of every trace: 15 cycles grew the process by ~200 MiB. The
    # bound is the soak's (bench/soak.py MAX_CYCLE_SLOPE_MIB, 50 MiB per 200 cycles).
    soak = load_soak()
    cycles = 15

    def cycle(seed: int) -> None:
        env = gym.make("MCFFDrive-v0", **SMALL)
        try:
            env.reset(seed=seed)
            env.step(1)
        finally:
            env.close()

    for seed in range(soak.WARMUP_CYCLES):  # caches fill (measured: 3 cycles)
        cycle(seed)
    start = soak.rss_mib()
    for seed in range(cycles):
        cycle(seed)
    growth = soak.rss_mib() - start
    assert growth < soak.MAX_CYCLE_SLOPE_MIB * cycles, growth


def test_the_soak_fails_on_memory_growth() -> None:
    soak = load_soak()
    level = soak.SoakResult(rss_cycle_series_mib=[400.0 + 0.01 * (i % 3) for i in range(50)])
    level.rss_after_preset_mib = {name: 400.0 for name in PRESET_NAMES}
    assert level.memory_ok and level.ok
    assert soak.slope([1.0, 3.0, 5.0]) == pytest.approx(2.0)
    leaking = soak.SoakResult(rss_cycle_series_mib=[400.0 + 12.3 * i for i in range(50)])
    assert leaking.rss_cycle_slope_mib == pytest.approx(12.3)
    assert not leaking.memory_ok and not leaking.ok
    growing = soak.SoakResult()
    growing.rss_after_preset_mib = {name: 400.0 + 5.0 * i for i, name in enumerate(PRESET_NAMES)}
    assert growing.rss_preset_slope_mib == pytest.approx(5.0) and not growing.ok
    assert "rss_cycle_slope_mib" in leaking.to_dict() and leaking.to_dict()["ok"] is False
