"""Soak test of MCFFDrive-v0.

    python bench/soak.py --steps 10000 --json OUT [--cycles 500] [--perception mcff]

1. ``--steps`` random actions spread evenly over every weather preset
   (``mcff_gym.sensing.degradation.PRESET_NAMES``, severity drawn per episode):
   every observation must be finite and inside the observation space, and
   no step may raise. Resident memory (``/proc/self/statm``) is sampled every
   ``RSS_EVERY_STEPS`` steps (reported: a live env's RSS climbs in steps, the
   allocator's high-water marks) and after each preset's env is closed: the
   least-squares slope of the second half of that series must stay below
   ``MAX_PRESET_SLOPE_MIB`` per env (the first half is warm-up, a leak goes on).
2. ``--cycles`` construct / reset / step / close cycles: the open pybullet
   clients (``pybullet.getConnectionInfo`` over the client ids) and the open
   file descriptors (``/proc/self/fd``) must come back to their starting counts,
   and the resident memory after each cycle (past ``WARMUP_CYCLES``) must grow
   by less than ``MAX_CYCLE_SLOPE_MIB`` per cycle (least-squares slope).

The perception defaults to the shipped MCFF detector (``--perception mcff``).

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
WARMUP_CYCLES = 3
"""Cycles before the memory series starts (allocator and renderer caches fill in them)."""
MAX_CYCLE_SLOPE_MIB = 0.25
"""Largest accepted RSS slope over make/close cycles, MiB per cycle (50 MiB per 200)."""
RSS_EVERY_STEPS = 50
"""Steps between RSS samples of the step soak."""
MAX_PRESET_SLOPE_MIB = 2.0
"""Largest accepted slope of the RSS after each preset's env closed, MiB per env."""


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
    """Resident set size of this process in MiB (Linux ``/proc/self/statm``, pages)."""
    with open("/proc/self/statm", encoding="ascii") as statm:
        resident_pages = int(statm.read().split()[1])
    return resident_pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def slope(values: list[float]) -> float:
    """Least-squares slope of ``values`` against their index (units per sample); 0 if < 2."""
    if len(values) < 2:
        return 0.0
    return float(np.polyfit(np.arange(len(values), dtype=np.float64), values, 1)[0])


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
    rss_step_series_mib: list[float] = field(default_factory=list)
    """RSS every ``RSS_EVERY_STEPS`` steps after the warm-up episode."""
    cycles: int = 0
    rss_cycle_series_mib: list[float] = field(default_factory=list)
    """RSS after each cycle past ``WARMUP_CYCLES``."""
    pybullet_clients_before: int = 0
    pybullet_clients_after: int = 0
    fds_before: int = 0
    fds_after: int = 0
    elapsed_s: float = 0.0

    @property
    def rss_growth_mib(self) -> float:
        return self.rss_end_mib - self.rss_start_mib

    @property
    def rss_step_slope_mib_per_1k(self) -> float:
        """RSS slope over the second half of the step soak, MiB per 1000 steps."""
        series = self.rss_step_series_mib
        return slope(series[len(series) // 2 :]) * 1000.0 / RSS_EVERY_STEPS

    @property
    def rss_cycle_slope_mib(self) -> float:
        """RSS slope over the make/close cycles, MiB per cycle."""
        return slope(self.rss_cycle_series_mib)

    @property
    def rss_preset_slope_mib(self) -> float:
        """RSS slope after each preset's env closed, second half of the presets, MiB per env."""
        series = list(self.rss_after_preset_mib.values())
        return slope(series[len(series) // 2 :])

    @property
    def memory_ok(self) -> bool:
        return (
            self.rss_preset_slope_mib < MAX_PRESET_SLOPE_MIB
            and self.rss_cycle_slope_mib < MAX_CYCLE_SLOPE_MIB
        )

    @property
    def ok(self) -> bool:
        return (
            not self.exceptions
            and self.nonfinite_observations == 0
            and self.out_of_space_observations == 0
            and self.pybullet_clients_after == self.pybullet_clients_before
            and self.fds_after <= self.fds_before
            and self.memory_ok
        )

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["rss_growth_mib"] = self.rss_growth_mib
        out["rss_step_slope_mib_per_1k"] = self.rss_step_slope_mib_per_1k
        out["rss_preset_slope_mib"] = self.rss_preset_slope_mib
        out["rss_cycle_slope_mib"] = self.rss_cycle_slope_mib
        out["memory_ok"] = self.memory_ok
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
                if (result.steps + done_steps) % RSS_EVERY_STEPS == 0:
                    result.rss_step_series_mib.append(rss_mib())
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
    """``cycles`` times: make, reset, one step, close; client and fd counts and the RSS
    after each cycle past ``WARMUP_CYCLES`` into ``result``."""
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
        if i >= WARMUP_CYCLES:
            result.rss_cycle_series_mib.append(rss_mib())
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
    parser.add_argument("--perception", default="mcff", choices=("mcff", "oracle", "blind"))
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
