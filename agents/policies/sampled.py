"""Evaluate a PPO policy as it acted in training: actions drawn from its distribution.

SB3 trains an actor-critic policy on actions sampled from its distribution but
``predict(deterministic=True)`` returns the distribution's mode, so a policy
that met its cost limit in training can behave differently when evaluated.
:class:`SampledPolicy` measures the training-time behaviour:

- Draws come from an explicit ``np.random.Generator`` that ``reseed`` makes
  from the episode's reset seed, never from torch's global generator, so an
  evaluation is reproducible and independent of the episodes before it.
- Common random numbers: a discrete action is the inverse CDF of one uniform
  per step, a continuous one ``mean + std * eps`` with one standard normal
  vector per step, so two policies evaluated on the same seeds meet the same
  draws as well as the same traffic.

Only SB3 actor-critic policies (PPO, A2C) have the distribution this needs;
DQN (epsilon-greedy exploration) and SAC (a squashed Gaussian) are refused.
"""

from __future__ import annotations

from typing import Any

import numpy as np

SAMPLING_STREAM = 0x5A3D
"""Second word of the generator's seed, so the draws never reuse the env's own stream."""


def actor_critic_policy(model: Any) -> Any:
    """``model.policy`` if it is an SB3 actor-critic policy (PPO, A2C), else a ValueError.

    Only those have an action distribution: DQN acts greedily on Q-values.
    """
    from stable_baselines3.common.policies import ActorCriticPolicy

    policy = getattr(model, "policy", None)
    if not isinstance(policy, ActorCriticPolicy):
        raise ValueError(
            f"{type(model).__name__} has no action distribution: sampled actions and the "
            "bounds probe need an SB3 actor-critic policy (PPO, A2C)"
        )
    return policy


def action_distribution(policy: Any, observation: Any) -> Any:
    """The torch action distribution of an actor-critic ``policy`` for one observation or a
    batch, in evaluation mode and without gradients."""
    import torch

    policy.set_training_mode(False)
    obs_tensor, _ = policy.obs_to_tensor(observation)
    with torch.no_grad():
        return policy.get_distribution(obs_tensor).distribution


class SampledPolicy:
    """An SB3 actor-critic model whose ``predict`` samples with a seeded generator.

    ``predict(..., deterministic=True)`` still gives the mode, as SB3's does.
    """

    def __init__(self, model: Any) -> None:
        self.model = model
        self.policy = actor_critic_policy(model)
        self.rng = np.random.default_rng([0, SAMPLING_STREAM])

    def reseed(self, seed: int) -> None:
        """Restart the draws for an episode reset with ``seed`` (an integer >= 0)."""
        self.rng = np.random.default_rng([int(seed), SAMPLING_STREAM])

    def predict(
        self,
        observation: Any,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, Any]:
        """One observation -> (action, state), sampled unless ``deterministic``."""
        if deterministic:
            action, state = self.model.predict(
                observation, state=state, episode_start=episode_start, deterministic=True
            )
            return np.asarray(action), state
        import torch
        from gymnasium import spaces

        distribution = action_distribution(self.policy, observation)
        if not isinstance(distribution, list) and distribution.batch_shape[:1] != (1,):
            # One generator draw per step would be shared across a batch's rows.
            raise ValueError(
                f"SampledPolicy takes one observation at a time, got a batch of "
                f"{tuple(distribution.batch_shape)[:1]}"
            )
        if isinstance(distribution, torch.distributions.Categorical):
            probs = distribution.probs.double().numpy().reshape(-1)  # (n,)
            return np.asarray(sample_categorical(probs, self.rng.random())), state
        space = self.policy.action_space
        if isinstance(distribution, torch.distributions.Normal) and isinstance(space, spaces.Box):
            mean = distribution.mean.double().numpy().reshape(space.shape)
            std = distribution.stddev.double().numpy().reshape(space.shape)
            eps = self.rng.standard_normal(space.shape)
            # SB3's predict clips a non-squashed Gaussian action to the space the same way.
            return np.clip(mean + std * eps, space.low, space.high).astype(space.dtype), state
        raise ValueError(
            "sampled actions support a Discrete (categorical) or Box (Gaussian) policy, "
            f"got {type(distribution).__name__} over {space}"
        )


def sampled(policy: Any) -> SampledPolicy:
    """``policy`` as a :class:`SampledPolicy` (itself if it is one already)."""
    return policy if isinstance(policy, SampledPolicy) else SampledPolicy(policy)


def sample_categorical(probs: np.ndarray, u: float) -> int:
    """Inverse-CDF draw: the first index whose cumulative probability exceeds ``u``.

    ``probs`` (n,) non-negative with a positive sum (normalised here); ``u`` in
    [0, 1). A zero-probability action is never drawn.
    """
    p = np.asarray(probs, dtype=float)
    if p.ndim != 1 or p.size == 0 or np.any(p < 0) or not np.isfinite(p).all() or p.sum() <= 0:
        raise ValueError(f"probs must be non-empty, finite, >= 0, with a positive sum, got {p}")
    if not 0.0 <= u < 1.0:
        raise ValueError(f"u must lie in [0, 1), got {u}")
    cdf = np.cumsum(p / p.sum())
    index = int(np.searchsorted(cdf, u, side="right"))
    # Rounding can leave cdf[-1] a hair below 1: take the last action with mass.
    return min(index, int(np.flatnonzero(p)[-1]))
