"""A permutation-invariant features extractor for MCFFDrive's Dict observation.

The observation (see ``mcff_gym/observation.py``) holds a set of up to K
detected objects in fixed slots, nearest first, with a validity mask. The slot
order is an artefact of sorting, not information, and an invalid slot is
zero padding, not an object at the ego's position; so the extractor is a deep
set (Zaheer et al. 2017): a shared per-slot MLP ``phi``, masked mean and max
pooling over the valid slots, and an MLP ``rho`` of the pooled vector. An
empty set (no valid slot) gives a learned embedding instead of the pool, so
that it is never NaN and never confused with "one object with zero features".
The pooled set feature is concatenated with MLPs of ``ego`` and ``scene``.

Use with any SB3 algorithm that takes a Dict observation::

    PPO("MultiInputPolicy", env, policy_kwargs=dict(
        features_extractor_class=ObjectSetExtractor,
        features_extractor_kwargs=dict(slot_dim=64)))

The per-lane certified clear range (``clear_range``) and the sensor-condition
summary (``sensor_condition``), where the space has them, join ``scene`` in
the scene MLP; a space without them (a policy trained before they existed)
builds the same network as before. Other keys (the optional raw
``rgb``/``lidar`` arrays) are ignored: the extractor reads the detector's
output, not the sensors.
"""

from __future__ import annotations

import torch
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

REQUIRED_KEYS = ("ego", "objects", "mask", "scene")
"""Observation keys the extractor reads."""
CONTEXT_KEYS = ("clear_range", "sensor_condition")
"""Vector keys read with ``scene`` when the observation space has them."""

_MASKED_FILL = -1e9
"""Stands in for -inf in the masked max: finite, so no inf * 0 = NaN in the backward pass."""


def _mlp(in_dim: int, hidden: int, out_dim: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(in_dim, hidden), nn.ReLU(), nn.Linear(hidden, out_dim), nn.ReLU()
    )


def masked_mean_max(
    slots: torch.Tensor, mask: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Mean and max over the valid slots of a padded set.

    ``slots`` (B, K, D), ``mask`` (B, K) bool. Returns ``(mean, max, empty)``:
    mean and max (B, D) over the slots where ``mask`` is true (values of invalid
    slots never reach them), and ``empty`` (B,) bool, true where no slot is
    valid; there mean is 0 and max is a large negative number, for the caller to
    replace.
    """
    weights = mask.to(slots.dtype).unsqueeze(-1)  # (B, K, 1)
    count = weights.sum(dim=1)  # (B, 1)
    # torch.where (not multiplication) so that NaN/inf in an invalid slot cannot leak.
    zeroed = torch.where(mask.unsqueeze(-1), slots, torch.zeros_like(slots))
    mean = zeroed.sum(dim=1) / count.clamp(min=1.0)  # (B, D)
    filled = torch.where(mask.unsqueeze(-1), slots, torch.full_like(slots, _MASKED_FILL))
    maximum = filled.max(dim=1).values  # (B, D)
    return mean, maximum, count.squeeze(-1) == 0


class ObjectSetExtractor(BaseFeaturesExtractor):
    """Deep-set features of the detected objects, with ego and scene MLPs.

    Input: the Dict observation of MCFFDrive-v0, batched: ``objects`` (B, K, F),
    ``mask`` (B, K) (a slot is valid where mask > 0.5), ``ego`` (B, E),
    ``scene`` (B, S). Output (B, features_dim) with
    ``features_dim = set_dim + ego_dim + scene_dim``.

    The output is invariant to permuting the K slots (together with the mask)
    up to float rounding of the sum, and does not depend on the values in
    invalid slots.

    :param slot_dim: width of ``phi``'s output per slot (the pooled vector is 2x this).
    :param set_dim: width of ``rho``'s output, the set feature.
    :param ego_dim: width of the ego MLP's output.
    :param scene_dim: width of the scene MLP's output.
    :param hidden_dim: hidden width of every MLP.
    """

    def __init__(
        self,
        observation_space: spaces.Dict,
        slot_dim: int = 64,
        set_dim: int = 64,
        ego_dim: int = 32,
        scene_dim: int = 16,
        hidden_dim: int = 64,
    ) -> None:
        if not isinstance(observation_space, spaces.Dict):
            raise ValueError(
                f"observation_space must be a gymnasium.spaces.Dict, got {type(observation_space)}"
            )
        missing = [key for key in REQUIRED_KEYS if key not in observation_space.spaces]
        if missing:
            raise ValueError(
                f"observation_space lacks the keys {missing}; it must have {REQUIRED_KEYS}"
            )
        for name, value in (
            ("slot_dim", slot_dim),
            ("set_dim", set_dim),
            ("ego_dim", ego_dim),
            ("scene_dim", scene_dim),
            ("hidden_dim", hidden_dim),
        ):
            if value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value}")
        objects_shape = observation_space["objects"].shape
        mask_shape = observation_space["mask"].shape
        if objects_shape is None or len(objects_shape) != 2:
            raise ValueError(f"observation 'objects' must have shape (K, F), got {objects_shape}")
        if mask_shape != objects_shape[:1]:
            raise ValueError(
                f"observation 'mask' must have shape ({objects_shape[0]},), got {mask_shape}"
            )
        ego_shape = observation_space["ego"].shape
        scene_shape = observation_space["scene"].shape
        if ego_shape is None or len(ego_shape) != 1 or scene_shape is None or len(scene_shape) != 1:
            raise ValueError(
                f"observations 'ego' and 'scene' must be vectors, got {ego_shape}, {scene_shape}"
            )
        super().__init__(observation_space, features_dim=set_dim + ego_dim + scene_dim)
        self.phi = _mlp(objects_shape[1], hidden_dim, slot_dim)
        self.rho = _mlp(2 * slot_dim, hidden_dim, set_dim)
        # Small random start so that the empty set is distinguishable from any pool at init.
        self.empty_pool = nn.Parameter(0.01 * torch.randn(2 * slot_dim))
        self.ego_net = _mlp(ego_shape[0], hidden_dim, ego_dim)
        self.context_keys = tuple(k for k in CONTEXT_KEYS if k in observation_space.spaces)
        context_dim = 0
        for key in self.context_keys:
            shape = observation_space[key].shape
            if shape is None or len(shape) != 1:
                raise ValueError(f"observation {key!r} must be a vector, got {shape}")
            context_dim += shape[0]
        self.scene_net = _mlp(scene_shape[0] + context_dim, hidden_dim, scene_dim)

    def forward(self, observations: dict[str, torch.Tensor]) -> torch.Tensor:
        valid = observations["mask"] > 0.5  # (B, K)
        objects = observations["objects"].float()  # (B, K, F)
        # Zero the padding before phi: non-finite padding would otherwise reach the
        # weight gradients (0 * NaN), even though the pooling never reads it.
        objects = torch.where(valid.unsqueeze(-1), objects, torch.zeros_like(objects))
        per_slot = self.phi(objects)  # (B, K, slot_dim)
        mean, maximum, empty = masked_mean_max(per_slot, valid)
        pooled = torch.cat([mean, maximum], dim=-1)  # (B, 2 slot_dim)
        pooled = torch.where(empty.unsqueeze(-1), self.empty_pool.expand_as(pooled), pooled)
        return torch.cat(
            [
                self.rho(pooled),
                self.ego_net(observations["ego"].float()),
                self.scene_net(
                    torch.cat(
                        [observations[k].float() for k in ("scene", *self.context_keys)], dim=-1
                    )
                ),
            ],
            dim=-1,
        )
