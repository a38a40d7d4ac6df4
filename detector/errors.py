"""The one exception family of MCFF-Gym.

Every error that user input can cause is an :class:`MCFFError`; the ``mcff``
command line turns any of them into one line on stderr and exit status 2.
Each subclass also keeps the built-in base it had before the family existed
(``ValueError``, ``FileNotFoundError``), so ``except ValueError`` still works.
The family lives in ``detector``, the lowest package, so that ``mcff_gym``
and ``agents`` can raise and catch it without importing upwards.
"""

from __future__ import annotations

__all__ = [
    "CheckpointError",
    "ConfigError",
    "DataError",
    "MCFFError",
    "MissingCheckpointError",
    "PolicyError",
]


class MCFFError(Exception):
    """Base of every error that bad input to MCFF-Gym raises."""


class ConfigError(MCFFError, ValueError):
    """A configuration field outside its allowed range; the message names the field."""


class DataError(MCFFError, ValueError):
    """A data folder or file is missing or malformed; the message names the file."""


class CheckpointError(MCFFError, ValueError):
    """A checkpoint file is missing, unreadable or from an incompatible version."""


class MissingCheckpointError(CheckpointError, FileNotFoundError):
    """The checkpoint file does not exist; the message says how to make it."""


class PolicyError(MCFFError, ValueError):
    """A policy file is not an SB3 model, or it does not fit the environment."""
