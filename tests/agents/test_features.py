"""ObjectSetExtractor: permutation invariance, masking, the empty set, SB3 compatibility."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch
from gymnasium import spaces
from hypothesis import given, settings
from hypothesis import strategies as st

from agents.features import ObjectSetExtractor, masked_mean_max

K = 6
F = 14


def _space(k: int = K) -> spaces.Dict:
    return spaces.Dict(
        {
            "ego": spaces.Box(-1.0, 1.0, shape=(6,), dtype=np.float32),
            "objects": spaces.Box(-5.0, 5.0, shape=(k, F), dtype=np.float32),
            "mask": spaces.Box(0.0, 1.0, shape=(k,), dtype=np.float32),
            "scene": spaces.Box(0.0, 1.0, shape=(3,), dtype=np.float32),
        }
    )


def _batch(rng: np.random.Generator, batch: int, valid: np.ndarray) -> dict[str, torch.Tensor]:
    return {
        "ego": torch.as_tensor(rng.uniform(-1, 1, (batch, 6)), dtype=torch.float32),
        "objects": torch.as_tensor(rng.uniform(-1, 1, (batch, K, F)), dtype=torch.float32),
        "mask": torch.as_tensor(valid, dtype=torch.float32),
        "scene": torch.as_tensor(rng.uniform(0, 1, (batch, 3)), dtype=torch.float32),
    }


@pytest.fixture(scope="module")
def extractor() -> ObjectSetExtractor:
    torch.manual_seed(0)
    return ObjectSetExtractor(_space()).eval()


def test_masked_mean_max_known_values() -> None:
    slots = torch.tensor([[[1.0, -2.0], [3.0, 4.0], [100.0, 100.0]]])
    mask = torch.tensor([[True, True, False]])
    mean, maximum, empty = masked_mean_max(slots, mask)
    torch.testing.assert_close(mean, torch.tensor([[2.0, 1.0]]))
    torch.testing.assert_close(maximum, torch.tensor([[3.0, 4.0]]))
    assert not bool(empty[0])


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_invariant_to_permuting_slots(extractor: ObjectSetExtractor, seed: int) -> None:
    rng = np.random.default_rng(seed)
    valid = rng.uniform(size=(4, K)) < 0.6
    obs = _batch(rng, 4, valid)
    perm = torch.as_tensor(rng.permutation(K))
    permuted = dict(obs, objects=obs["objects"][:, perm], mask=obs["mask"][:, perm])
    with torch.no_grad():
        torch.testing.assert_close(extractor(permuted), extractor(obs), atol=1e-5, rtol=1e-5)


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_masked_slots_do_not_matter(extractor: ObjectSetExtractor, seed: int) -> None:
    rng = np.random.default_rng(seed)
    valid = rng.uniform(size=(4, K)) < 0.5
    obs = _batch(rng, 4, valid)
    noise = torch.as_tensor(rng.normal(0, 50, (4, K, F)), dtype=torch.float32)
    invalid = torch.as_tensor(~valid).unsqueeze(-1)
    changed = dict(obs, objects=torch.where(invalid, noise, obs["objects"]))
    with torch.no_grad():
        torch.testing.assert_close(extractor(changed), extractor(obs))


def test_valid_slot_does_matter(extractor: ObjectSetExtractor) -> None:
    # Guards the two tests above against an extractor that ignores the objects altogether.
    rng = np.random.default_rng(1)
    obs = _batch(rng, 1, np.ones((1, K), dtype=bool))
    changed = dict(obs, objects=obs["objects"].clone())
    changed["objects"][0, 0] += 3.0
    with torch.no_grad():
        assert not torch.allclose(extractor(changed), extractor(obs))


def test_empty_set_is_finite_learned_and_differentiable() -> None:
    torch.manual_seed(0)
    extractor = ObjectSetExtractor(_space())
    rng = np.random.default_rng(2)
    obs = _batch(rng, 3, np.zeros((3, K), dtype=bool))
    obs["objects"] = torch.full_like(obs["objects"], float("nan"))  # padding may be anything
    out = extractor(obs)
    assert out.shape == (3, extractor.features_dim)
    assert torch.isfinite(out).all()
    out.sum().backward()
    assert extractor.empty_pool.grad is not None
    assert torch.isfinite(extractor.empty_pool.grad).all()
    assert extractor.empty_pool.grad.abs().sum() > 0
    for parameter in extractor.parameters():
        if parameter.grad is not None:
            assert torch.isfinite(parameter.grad).all()
    # Empty set and one valid slot differ: the empty embedding is not "a zero object".
    one = dict(obs, objects=torch.zeros_like(obs["objects"]), mask=obs["mask"].clone())
    one["mask"][:, 0] = 1.0
    with torch.no_grad():
        assert not torch.allclose(extractor(one), extractor(obs))


def test_rejects_space_without_mask() -> None:
    space = _space()
    del space.spaces["mask"]
    with pytest.raises(ValueError, match="mask"):
        ObjectSetExtractor(space)


def test_rejects_bad_width() -> None:
    with pytest.raises(ValueError, match="slot_dim"):
        ObjectSetExtractor(_space(), slot_dim=0)


@pytest.mark.parametrize("algo", ["ppo", "dqn", "sac"])
def test_builds_with_sb3_algorithms(algo: str) -> None:
    from stable_baselines3 import DQN, PPO, SAC

    space = _space()
    discrete = spaces.Discrete(5)
    continuous = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
    kwargs: dict[str, Any] = {"features_extractor_class": ObjectSetExtractor}
    space.seed(3)
    obs = {key: np.stack([sub.sample() for _ in range(2)]) for key, sub in space.spaces.items()}
    if algo == "ppo":
        policy = PPO.policy_aliases["MultiInputPolicy"](space, discrete, lambda _: 3e-4, **kwargs)
    elif algo == "dqn":
        policy = DQN.policy_aliases["MultiInputPolicy"](space, discrete, lambda _: 3e-4, **kwargs)
    else:
        policy = SAC.policy_aliases["MultiInputPolicy"](space, continuous, lambda _: 3e-4, **kwargs)
    actions, _ = policy.predict(obs, deterministic=True)
    assert actions.shape[0] == 2
    assert all((discrete if algo != "sac" else continuous).contains(a) for a in actions)


def test_the_clear_range_and_condition_join_the_scene_when_the_space_has_them() -> None:
    space = spaces.Dict(
        {
            **_space().spaces,
            "clear_range": spaces.Box(0.0, 1.0, shape=(5,), dtype=np.float32),
            "sensor_condition": spaces.Box(0.0, 1.0, shape=(11,), dtype=np.float32),
        }
    )
    torch.manual_seed(0)
    with_context = ObjectSetExtractor(space).eval()
    assert with_context.context_keys == ("clear_range", "sensor_condition")
    assert with_context.scene_net[0].in_features == 3 + 5 + 11
    rng = np.random.default_rng(3)
    batch = _batch(rng, 4, np.ones((4, K), dtype=bool))
    batch["clear_range"] = torch.ones(4, 5)
    batch["sensor_condition"] = torch.full((4, 11), 0.5)
    with torch.no_grad():
        far = with_context(batch)
        batch["clear_range"] = torch.zeros(4, 5)
        near = with_context(batch)
    assert not torch.allclose(far, near)  # the range reaches the features
    # Without the keys: the network of a policy trained before them, unchanged.
    assert ObjectSetExtractor(_space()).scene_net[0].in_features == 3
