"""Constant baselines (always IDLE, always SLOWER) with SB3's ``predict`` interface.

They bound what caution alone earns: MCFFDrive's reward has no survival bonus,
so a learned policy must beat them on return while keeping their low
collision rate.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from highway_env.envs.common.action import DiscreteMetaAction

ACTION_INDEX: dict[str, int] = {
    name: index for index, name in DiscreteMetaAction.ACTIONS_ALL.items()
}
"""highway-env's discrete meta-actions by name: LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER."""


def batch_size(observation: dict[str, Any]) -> int | None:
    """Batch size of a Dict observation (``mask`` (K,) or (B, K)); None when unbatched."""
    mask = np.asarray(observation["mask"])
    if mask.ndim == 1:
        return None
    if mask.ndim == 2:
        return int(mask.shape[0])
    raise ValueError(f"observation 'mask' must have shape (K,) or (B, K), got {mask.shape}")


class ConstantPolicy:
    """Always the same discrete meta-action, named (``"IDLE"``) or by index."""

    def __init__(self, action: str | int) -> None:
        if isinstance(action, str):
            if action.upper() not in ACTION_INDEX:
                raise ValueError(f"action must be one of {tuple(ACTION_INDEX)}, got {action!r}")
            self.action = ACTION_INDEX[action.upper()]
        else:
            if action not in ACTION_INDEX.values():
                raise ValueError(
                    f"action must be an index in 0..{len(ACTION_INDEX) - 1}, got {action}"
                )
            self.action = int(action)

    def predict(
        self,
        observation: dict[str, Any],
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, None]:
        """``(action, None)``: shape () for one observation, (B,) for a batch, int64."""
        batch = batch_size(observation)
        shape: tuple[int, ...] = () if batch is None else (batch,)
        return np.full(shape, self.action, dtype=np.int64), None
