"""Sampled (training-time) actions: inverse-CDF draws, seeding, the policies refused."""

from __future__ import annotations

from statistics import NormalDist

import gymnasium as gym
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from stable_baselines3 import DQN, PPO, SAC

from agents.policies.constant import ConstantPolicy
from agents.policies.sampled import SampledPolicy, sample_categorical


@pytest.mark.parametrize(
    ("u", "index"), [(0.0, 0), (0.1, 0), (0.2, 1), (0.69, 1), (0.7, 2), (0.999, 2)]
)
def test_sample_categorical_inverts_the_cdf(u: float, index: int) -> None:
    # cdf = [0.2, 0.7, 1.0]: u lands in the first bin whose cdf exceeds it.
    assert sample_categorical(np.array([0.2, 0.5, 0.3]), u) == index


def test_sample_categorical_never_draws_a_zero_probability_action() -> None:
    probs = np.array([0.0, 1.0, 0.0])
    for u in (0.0, 0.5, np.nextafter(1.0, 0.0)):
        assert sample_categorical(probs, u) == 1
    # Unnormalised weights are normalised: [0, 3, 1] is [0, 0.75, 0.25].
    assert sample_categorical(np.array([0.0, 3.0, 1.0]), 0.74) == 1
    assert sample_categorical(np.array([0.0, 3.0, 1.0]), 0.76) == 2


@pytest.mark.parametrize(
    ("probs", "u"),
    [([], 0.5), ([0.5, -0.1], 0.5), ([0.0, 0.0], 0.5), ([np.nan, 1.0], 0.5), ([1.0], 1.0)],
)
def test_sample_categorical_rejects_bad_input(probs: list[float], u: float) -> None:
    with pytest.raises(ValueError, match="probs|u must"):
        sample_categorical(np.array(probs), u)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(0.0, 1.0), min_size=1, max_size=6).filter(lambda p: sum(p) > 1e-3))
def test_sample_categorical_on_a_uniform_grid_gives_the_probabilities(probs: list[float]) -> None:
    # N evenly spaced u: each action is drawn N * p times, up to one at each bin edge.
    n = 1000
    p = np.array(probs) / sum(probs)
    draws = [sample_categorical(np.array(probs), (i + 0.5) / n) for i in range(n)]
    counts = np.bincount(draws, minlength=len(p))
    assert np.all(np.abs(counts - n * p) <= 1.0 + 1e-9)
    assert np.all(counts[p == 0] == 0)


def _ppo(env_id: str) -> PPO:
    return PPO("MlpPolicy", gym.make(env_id), seed=0, device="cpu")


def test_discrete_draws_follow_the_policy_distribution_and_the_seed() -> None:
    model = _ppo("CartPole-v1")
    obs = np.array([0.1, -0.2, 0.05, 0.3], dtype=np.float32)
    obs_tensor, _ = model.policy.obs_to_tensor(obs)
    with torch.no_grad():
        categorical = model.policy.get_distribution(obs_tensor).distribution
    assert isinstance(categorical, torch.distributions.Categorical)
    probs = categorical.probs.numpy().reshape(-1)
    sampler = SampledPolicy(model)
    sampler.reseed(3)
    first = [int(sampler.predict(obs)[0]) for _ in range(1000)]
    # Binomial: the frequency of action 1 within 5 standard errors of its probability.
    se = np.sqrt(probs[1] * (1 - probs[1]) / len(first))
    assert abs(np.mean(first) - probs[1]) < 5 * se
    sampler.reseed(3)
    assert [int(sampler.predict(obs)[0]) for _ in range(1000)] == first
    sampler.reseed(4)
    assert [int(sampler.predict(obs)[0]) for _ in range(1000)] != first
    # deterministic=True is SB3's mode.
    mode, _ = model.predict(obs, deterministic=True)
    assert int(sampler.predict(obs, deterministic=True)[0]) == int(mode)


def test_a_batch_of_observations_is_refused() -> None:
    sampler = SampledPolicy(_ppo("CartPole-v1"))
    with pytest.raises(ValueError, match="one observation"):
        sampler.predict(np.zeros((3, 4), dtype=np.float32))


def test_torch_global_generator_is_left_alone() -> None:
    sampler = SampledPolicy(_ppo("CartPole-v1"))
    obs = np.zeros(4, dtype=np.float32)
    torch.manual_seed(11)
    expected = torch.rand(3)
    torch.manual_seed(11)
    sampler.reseed(0)
    for _ in range(20):
        sampler.predict(obs)
    assert torch.equal(torch.rand(3), expected)


def test_continuous_draws_have_the_gaussian_moments_and_stay_in_the_space() -> None:
    model = _ppo("Pendulum-v1")
    obs = np.array([1.0, 0.0, 0.0], dtype=np.float32)
    obs_tensor, _ = model.policy.obs_to_tensor(obs)
    with torch.no_grad():
        dist = model.policy.get_distribution(obs_tensor).distribution
    assert isinstance(dist, torch.distributions.Normal)
    mean, std = float(dist.mean), float(dist.stddev)
    sampler = SampledPolicy(model)
    sampler.reseed(0)
    draws = np.array([sampler.predict(obs)[0] for _ in range(4000)]).reshape(-1)
    assert isinstance(model.action_space, gym.spaces.Box)
    low, high = model.action_space.low[0], model.action_space.high[0]
    assert np.all((draws >= low) & (draws <= high))
    # Clipping keeps the median and puts the Gaussian's tail mass on each bound.
    assert abs(np.median(draws) - mean) < 0.1 * std
    normal = NormalDist(mean, std)
    for at_bound, tail in ((draws == low, normal.cdf(low)), (draws == high, 1 - normal.cdf(high))):
        se = np.sqrt(tail * (1 - tail) / len(draws))
        assert abs(at_bound.mean() - tail) < 5 * se + 1e-3


@pytest.mark.parametrize("make", [lambda: DQN("MlpPolicy", gym.make("CartPole-v1"), device="cpu"),
                                  lambda: SAC("MlpPolicy", gym.make("Pendulum-v1"), device="cpu"),
                                  lambda: ConstantPolicy("IDLE")])  # fmt: skip
def test_policies_without_an_actor_critic_distribution_are_refused(make: object) -> None:
    with pytest.raises(ValueError, match="actor-critic"):
        SampledPolicy(make())  # type: ignore[operator]
