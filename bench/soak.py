"""Soak test of MCFFDrive-v0.

    python bench/soak.py --steps 10000 --json OUT [--cycles 500] [--perception oracle]

1. ``--steps`` random actions spread evenly over every weather preset
   (``mcff_gym.sensing.degradation.PRESET_NAMES``, severity drawn per episode):
   every observation must be finite and inside the observation space, and
   no step may raise. Resident memory (``/proc/self/status`` VmRSS) is
   sampled after a warm-up episode and at the end; its growth is reported.
2. ``--cycles`` construct / reset / step / close cycles: the open pybullet
   clients (``pybullet.getConnectionInfo`` over the client ids) and the open
   file descriptors (``/proc/self/fd``) must come back to their starting counts.

Exits with status 1 when a check fails; ``--json`` writes the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
import pybullet

import mcff_gym  # noqa: F401  (registers the environments)
from mcff_gym.sensing.degradation import PRESET_NAMES

MAX_CLIENT_ID = 256
"""Client ids probed for open pybullet connections."""


def open_pybullet_clients() -> int:
    """Number of connected pybullet clients of this process (ids 0 .. MAX_CLIENT_ID - 1)."""
    return sum(
        int(pybullet.getConnectionInfo(physicsClientId=i)["isConnected"])
        for i in range(MAX_CLIENT_ID)
    )


def open_file_descriptors() -> int:
    """Open file descriptors of this process (Linux ``/proc/self/fd``)."""
    return len(os.listdir("/proc/self/fd"))


def rss_mib() -> float:
    """Resident set size of this process in MiB (Linux ``/proc/self/status``)."""
    with open("/proc/self/status", encoding="ascii") as status:
        for line in status:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


@dataclass
class SoakResult:
    """Figures of one soak run (``--json``)."""

    steps: int = 0
    episodes: int = 0
    steps_per_preset: dict[str, int] = field(default_factory=dict)
    rss_after_preset_mib: dict[str, float] = field(default_factory=dict)
    nonfinite_observations: int = 0
    out_of_space_observations: int = 0
    exceptions: list[str] = field(default_factory=list)
    rss_start_mib: float = float("nan")
    rss_end_mib: float = float("nan")
    cycles: int = 0
    pybullet_clients_before: int = 0
    pybullet_clients_after: int = 0
    fds_before: int = 0
    fds_after: int = 0
    elapsed_s: float = 0.0

    @property
    def rss_growth_mib(self) -> float:
        return self.rss_end_mib - self.rss_start_mib

    @property
    def ok(self) -> bool:
        return (
            not self.exceptions
            and self.nonfinite_observations == 0
            and self.out_of_space_observations == 0
            and self.pybullet_clients_after == self.pybullet_clients_before
            and self.fds_after <= self.fds_before
        )

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["rss_growth_mib"] = self.rss_growth_mib
        out["ok"] = self.ok
        return out


def _finite(obs: dict[str, np.ndarray]) -> bool:
    return all(np.all(np.isfinite(np.asarray(v, dtype=np.float64))) for v in obs.values())


def soak_steps(
    steps: int,
    result: SoakResult,
    env_kwargs: dict[str, Any],
    seed: int = 0,
    presets: tuple[str, ...] = PRESET_NAMES,
) -> None:
    """``steps`` random steps spread over ``presets``, one env per preset, into ``result``."""
    rng = np.random.default_rng(seed)
    per_preset = np.full(len(presets), steps // len(presets))
    per_preset[: steps % len(presets)] += 1
    for k, (preset, count) in enumerate(zip(presets, per_preset.tolist(), strict=True)):
        env = gym.make("MCFFDrive-v0", weather=preset, **env_kwargs)
        env.action_space.seed(int(rng.integers(2**31)))
        done_steps = 0
        try:
            env.reset(seed=seed + k)
            if k == 0:
                # After the first episode's allocations (renderer caches, torch arenas).
                result.rss_start_mib = rss_mib()
            while done_steps < count:
                obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
                done_steps += 1
                result.nonfinite_observations += int(not _finite(obs))
                result.out_of_space_observations += int(not env.observation_space.contains(obs))
                if terminated or truncated:
                    result.episodes += 1
                    env.reset()
        except Exception as exc:  # noqa: BLE001 - the soak records every failure
            result.exceptions.append(f"{preset}: {type(exc).__name__}: {exc}")
        finally:
            env.close()
        result.steps += done_steps
        result.steps_per_preset[preset] = done_steps
        # After each env's close: a leak grows this series, allocator slack levels off.
        result.rss_after_preset_mib[preset] = rss_mib()
    result.rss_end_mib = rss_mib()


def reset_close_cycles(cycles: int, result: SoakResult, env_kwargs: dict[str, Any]) -> None:
    """``cycles`` times: make, reset, one step, close; client and fd counts into ``result``."""
    # One cycle first, so that lazily opened files (shared libraries, fonts) are not counted.
    env = gym.make("MCFFDrive-v0", **env_kwargs)
    env.reset(seed=0)
    env.close()
    result.pybullet_clients_before = open_pybullet_clients()
    result.fds_before = open_file_descriptors()
    for i in range(cycles):
        env = gym.make("MCFFDrive-v0", **env_kwargs)
        try:
            env.reset(seed=i)
            env.step(env.action_space.sample())
        except Exception as exc:  # noqa: BLE001 - the soak records every failure
            result.exceptions.append(f"cycle {i}: {type(exc).__name__}: {exc}")
        finally:
            env.close()
            env.close()  # closing twice must be safe
        result.cycles += 1
    result.pybullet_clients_after = open_pybullet_clients()
    result.fds_after = open_file_descriptors()


def run(steps: int, cycles: int, env_kwargs: dict[str, Any], seed: int = 0) -> SoakResult:
    """The whole soak (both parts) -> ``SoakResult``."""
    start = time.perf_counter()
    result = SoakResult()
    soak_steps(steps, result, env_kwargs, seed=seed)
    reset_close_cycles(cycles, result, env_kwargs)
    result.elapsed_s = time.perf_counter() - start
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=10_000, help="random steps in all (>= 0)")
    parser.add_argument("--cycles", type=int, default=500, help="make/reset/close cycles (>= 0)")
    parser.add_argument("--perception", default="oracle", choices=("mcff", "oracle", "blind"))
    parser.add_argument("--checkpoint", default="default", help="detector checkpoint (mcff/blind)")
    parser.add_argument("--vehicles", type=int, default=20, help="other vehicles per episode")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", default=None, help="write the figures here")
    args = parser.parse_args(argv)
    if args.steps < 0 or args.cycles < 0:
        parser.error("--steps and --cycles must be >= 0")
    env_kwargs: dict[str, Any] = {
        "perception": args.perception,
        "vehicles_count": args.vehicles,
        "online_calibration": True,
    }
    if args.perception != "oracle":
        env_kwargs["detector_checkpoint"] = args.checkpoint
    result = run(args.steps, args.cycles, env_kwargs, seed=args.seed)
    figures = result.to_dict()
    figures["env_kwargs"] = env_kwargs
    text = json.dumps(figures, indent=2)
    print(text)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as out:
            out.write(text + "\n")
    return 0 if result.ok else 1


if __name__ == "__main__":
    sys.exit(main())
