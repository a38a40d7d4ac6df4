"""MCFF-Gym: uncertainty-aware driving with a conformal camera-LiDAR fusion detector.

Importing the package is light: it loads neither pybullet nor torch, and
only registers the environments by string entry point (Gymnasium imports
``mcff_gym.drive_env`` at ``gym.make``):

- ``MCFFDrive-v0``: the MCFF detector's boxes and calibrated uncertainty;
- ``MCFFDriveOracle-v0``: ground-truth boxes with zero-width bounds;
- ``MCFFDriveBlind-v0``: the detector's boxes with the uncertainty zeroed.

Subprocess vector envs (SB3 ``SubprocVecEnv``, Gymnasium ``AsyncVectorEnv``)
import the package in each worker through the ``"mcff_gym:MCFFDrive-v0"``
form of the id.
"""

from gymnasium.envs.registration import register, registry

__version__ = "0.1.0"

ENTRY_POINT = "mcff_gym.drive_env:MCFFDriveEnv"

PERCEPTION_MODES: tuple[str, ...] = ("mcff", "oracle", "blind")
"""What the observation holds: the detector's boxes and bounds, the ground truth, or the
detector's boxes with the uncertainty zeroed. The one home of the modes."""

ENV_IDS: dict[str, str] = {
    "MCFFDrive-v0": "mcff",
    "MCFFDriveOracle-v0": "oracle",
    "MCFFDriveBlind-v0": "blind",
}
"""Registered ids and their ``perception`` mode."""

for _env_id, _mode in ENV_IDS.items():
    if _env_id not in registry:
        register(
            id=_env_id,
            entry_point=ENTRY_POINT,
            # No TimeLimit: the env truncates itself at ``duration_s``, so an episode lasts
            # as long at any ``policy_frequency_hz`` (a registered step count would not
            # follow the options given to ``gym.make``). highway-env registers the same way.
            kwargs={"perception": _mode},
        )
