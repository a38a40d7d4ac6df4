"""A policy trained on an older observation layout runs on the env's current one."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3.common.policies import MultiInputActorCriticPolicy

from agents.evaluate import policy_observation, run_episode
from agents.features import ObjectSetExtractor
from agents.policies.constant import ConstantPolicy
from detector.errors import PolicyError

OLD_KEYS = ("ego", "objects", "mask", "scene")
"""The observation the shipped policy was trained on (before the clear range)."""


class _Wrapped:
    """A policy whose space sits on its model, as ``SampledPolicy``'s does."""

    def __init__(self, model: Any) -> None:
        self.model = model

    def predict(self, observation: Any, **kwargs: Any) -> tuple[Any, Any]:
        return self.model.predict(observation, **kwargs)


def test_an_old_layout_policy_drives_the_current_env() -> None:
    env = gym.make("mcff_gym:MCFFDriveOracle-v0", vehicles_count=2, duration_s=2.0)
    try:
        full = env.observation_space
        assert isinstance(full, spaces.Dict)
        assert {"clear_range", "sensor_condition"} <= set(full.spaces)
        old = spaces.Dict({key: full[key] for key in OLD_KEYS})
        policy = MultiInputActorCriticPolicy(
            old,
            env.action_space,
            lambda _: 0.0,
            features_extractor_class=ObjectSetExtractor,
        )
        obs, _ = env.reset(seed=0)
        # SB3 refuses a dict holding a key its space lacks: the reason for the filter.
        with pytest.raises(KeyError, match="clear_range"):
            policy.predict(obs, deterministic=True)
        trimmed = policy_observation(policy, obs)
        assert set(trimmed) == set(OLD_KEYS)
        assert all(trimmed[key] is obs[key] for key in OLD_KEYS)
        policy.predict(trimmed, deterministic=True)
        assert set(policy_observation(_Wrapped(policy), obs)) == set(OLD_KEYS)
        assert run_episode(env, _Wrapped(policy), seed=1).steps == 2  # type: ignore[arg-type]
    finally:
        env.close()


def test_policies_without_a_space_see_everything_and_missing_keys_are_named() -> None:
    obs = {"ego": np.zeros(6), "clear_range": np.zeros(5)}
    assert policy_observation(ConstantPolicy("IDLE"), obs) is obs
    needy = _Wrapped(type("M", (), {"observation_space": spaces.Dict({"rgb": spaces.Box(0, 1)})}))
    with pytest.raises(PolicyError, match=r"\['rgb'\]"):
        policy_observation(needy, obs)
