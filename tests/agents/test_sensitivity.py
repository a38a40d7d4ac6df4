"""The bounds probe: widened observations, the blind view, and action shifts in closed form."""

from __future__ import annotations

import numpy as np
import pytest

from agents.constant_policy import ACTION_INDEX
from agents.sensitivity import (
    BLIND_VIEW,
    OBSERVED,
    action_sensitivity,
    sb3_action_probs,
    stack_observations,
    widened,
)
from mcff_gym.observation import (
    OBJ_DX,
    OBJ_HALF_X,
    OBJ_MAU,
    OBJ_NMI,
    SCENE_COUNT,
    SCENE_MAU,
    SCENE_NMI,
    UNCERTAINTY_FEATURES,
    WIDTH_FEATURES,
)

K, F, A = 4, 14, 5
SLOWER = ACTION_INDEX["SLOWER"]


def _batch(b: int = 6, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    mask = np.zeros((b, K), dtype=np.float32)
    counts = rng.integers(1, K + 1, size=b)
    for i, c in enumerate(counts):
        mask[i, :c] = 1.0
    objects = rng.uniform(0.0, 0.4, size=(b, K, F)).astype(np.float32) * mask[..., None]
    return {
        "ego": rng.uniform(-1, 1, size=(b, 6)).astype(np.float32),
        "objects": objects,
        "mask": mask,
        "scene": rng.uniform(0.0, 0.4, size=(b, 3)).astype(np.float32),
    }


def _softmax(logits: np.ndarray) -> np.ndarray:
    e = np.exp(logits)
    return e / e.sum(axis=1, keepdims=True)


def _slows_with_mau(observations: dict[str, np.ndarray]) -> np.ndarray:
    """Softmax with logit 10 * (the nearest object's MAU feature) on SLOWER, 0 elsewhere."""
    logits = np.zeros((len(observations["mask"]), A))
    logits[:, SLOWER] = 10.0 * observations["objects"][:, 0, OBJ_MAU]
    return _softmax(logits)


def _ignores_uncertainty(observations: dict[str, np.ndarray]) -> np.ndarray:
    logits = np.zeros((len(observations["mask"]), A))
    logits[:, SLOWER] = 10.0 * observations["objects"][:, 0, OBJ_DX]
    logits[:, 0] = observations["ego"][:, 0]
    return _softmax(logits)


def test_widened_scales_the_widths_only_and_clips_them() -> None:
    obs = _batch()
    obs["objects"][0, 0, OBJ_MAU] = 0.3
    before = {k: v.copy() for k, v in obs.items()}
    wide = widened(obs, 4.0)
    widths = list(WIDTH_FEATURES)
    np.testing.assert_allclose(
        wide["objects"][..., widths], np.minimum(4 * obs["objects"][..., widths], 1)
    )
    assert wide["objects"][0, 0, OBJ_MAU] == 1.0  # 1.2 clipped into the Box
    others = [c for c in range(F) if c not in widths]
    np.testing.assert_array_equal(wide["objects"][..., others], obs["objects"][..., others])
    np.testing.assert_allclose(
        wide["scene"][:, SCENE_MAU], np.minimum(4 * obs["scene"][:, SCENE_MAU], 1)
    )
    np.testing.assert_array_equal(wide["scene"][:, [SCENE_NMI, SCENE_COUNT]], obs["scene"][:, 1:])
    assert not wide["objects"][obs["mask"] == 0].any()  # empty slots stay empty
    for key in obs:
        np.testing.assert_array_equal(obs[key], before[key])  # the input is untouched
    np.testing.assert_array_equal(widened(obs, 1.0)["objects"], obs["objects"])
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="factor"):
            widened(obs, bad)


def test_a_policy_that_ignores_the_bounds_does_not_move() -> None:
    rows = action_sensitivity(_ignores_uncertainty, _batch(), factors=(2.0, 4.0))
    assert [r.variant for r in rows] == [OBSERVED, "widths x2", "widths x4", BLIND_VIEW]
    for r in rows:
        assert r.total_variation == pytest.approx(0.0, abs=1e-12) and r.changed == 0.0
        np.testing.assert_allclose(r.probs, rows[0].probs)


def test_the_shift_of_a_policy_that_reads_the_mau_matches_its_closed_form() -> None:
    obs = _batch(b=1)
    obs["objects"][0, 0, OBJ_MAU] = 0.1  # logit 1 observed, 2 at x2, 0 blind
    rows = action_sensitivity(_slows_with_mau, obs, factors=(2.0,))

    def p_slower(logit: float) -> float:
        return float(np.exp(logit) / (np.exp(logit) + A - 1))

    observed, wide, blind = rows
    assert observed.p("SLOWER") == pytest.approx(p_slower(1.0))
    assert wide.p("SLOWER") == pytest.approx(p_slower(2.0))
    assert blind.p("SLOWER") == pytest.approx(1 / A)
    # Total variation between two such rows: the SLOWER mass moved, |dp|.
    assert wide.total_variation == pytest.approx(p_slower(2.0) - p_slower(1.0))
    assert blind.total_variation == pytest.approx(p_slower(1.0) - 1 / A)
    assert (observed.changed, wide.changed) == (0.0, 0.0)  # SLOWER stays the most probable
    assert blind.changed == 1.0  # a five-way tie: argmax falls back to action 0


def test_the_blind_view_is_what_the_blind_perception_zeroes() -> None:
    obs = _batch()
    seen: list[dict[str, np.ndarray]] = []

    def record(o: dict[str, np.ndarray]) -> np.ndarray:
        seen.append(o)
        return np.full((len(o["mask"]), A), 1 / A)

    action_sensitivity(record, obs, factors=())
    blind = seen[-1]
    assert not blind["objects"][..., list(UNCERTAINTY_FEATURES)].any()
    assert not blind["scene"][:, [SCENE_MAU, SCENE_NMI]].any()
    np.testing.assert_array_equal(blind["scene"][:, SCENE_COUNT], obs["scene"][:, SCENE_COUNT])
    assert blind["objects"][..., OBJ_NMI].sum() == 0 and obs["objects"][..., OBJ_HALF_X].any()


def test_bad_inputs_are_refused() -> None:
    obs = _batch()
    with pytest.raises(ValueError, match="non-empty batch"):
        action_sensitivity(_slows_with_mau, {k: v[:0] for k, v in obs.items()})
    with pytest.raises(ValueError, match=r"\(6, A\)"):
        action_sensitivity(lambda o: np.full((2, A), 1 / A), obs)
    with pytest.raises(ValueError, match="summing to 1"):
        action_sensitivity(lambda o: np.full((len(o["mask"]), A), 0.5), obs)
    with pytest.raises(ValueError, match="no observations"):
        stack_observations([])


def test_sb3_probs_are_the_ppo_distribution_and_dqn_is_refused() -> None:
    import gymnasium as gym
    import torch
    from stable_baselines3 import DQN, PPO

    env = gym.make("MCFFDriveOracle-v0", vehicles_count=3, max_objects=K)
    try:
        frames = [env.reset(seed=s)[0] for s in range(3)]
        ppo = PPO("MultiInputPolicy", env, seed=0, device="cpu", n_steps=8, batch_size=8)
        dqn = DQN("MultiInputPolicy", env, seed=0, device="cpu", buffer_size=10)
    finally:
        env.close()
    batch = stack_observations(frames)
    assert batch["objects"].shape == (3, K, F)
    probs = sb3_action_probs(ppo)(batch)
    assert probs.shape == (3, A)
    for i, frame in enumerate(frames):
        tensor, _ = ppo.policy.obs_to_tensor(frame)
        with torch.no_grad():
            dist = ppo.policy.get_distribution(tensor).distribution
        assert isinstance(dist, torch.distributions.Categorical)
        np.testing.assert_allclose(probs[i], dist.probs.numpy().reshape(-1), rtol=1e-6)
    with pytest.raises(ValueError, match="DQN has no action distribution"):
        sb3_action_probs(dqn)
