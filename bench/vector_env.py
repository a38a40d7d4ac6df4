"""Gymnasium vector envs of MCFFDrive-v0: the docs' recipe run for a number of steps.

    python bench/vector_env.py --steps 200 [--num-envs 2] [--modes sync async] [--json OUT]

Each mode builds ``gymnasium.make_vec(ENV_ID, num_envs=N, vectorization_mode=MODE)``
(the default start method for ``"async"``), resets with seeds ``0 .. N - 1`` and
takes ``--steps`` random steps (sub-envs reset themselves at an episode's end).
Every observation must lie in the space and be finite, every reward finite,
and nothing may raise. Exits with status 1 when a check fails.

With both modes, ``speed_up`` is sync's time over async's: ``stepping``
counts only the ``vec.step`` calls (the steady state a training loop sees),
``whole_run`` includes building, resetting and closing the envs.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

import mcff_gym  # noqa: F401  (registers the environments)


@dataclass
class VectorRun:
    """Figures of one vector-env run."""

    mode: str
    num_envs: int
    steps: int = 0
    episodes: int = 0
    bad_observations: int = 0
    bad_rewards: int = 0
    errors: list[str] = field(default_factory=list)
    gt_counts_at_reset: list[int] = field(default_factory=list)
    elapsed_s: float = 0.0
    stepping_s: float = 0.0
    """Wall time inside ``vec.step`` alone: no building, reset, checks or closing."""

    @property
    def ok(self) -> bool:
        return not self.errors and self.bad_observations == 0 and self.bad_rewards == 0


def _finite(obs: dict[str, np.ndarray]) -> bool:
    return all(np.all(np.isfinite(np.asarray(v, dtype=np.float64))) for v in obs.values())


def run_vector(
    mode: str, steps: int, num_envs: int = 2, env_id: str = "MCFFDrive-v0", **kwargs: Any
) -> VectorRun:
    """``steps`` random steps of a ``num_envs`` vector env in ``mode`` -> :class:`VectorRun`."""
    result = VectorRun(mode=mode, num_envs=num_envs)
    start = time.perf_counter()
    vec = None
    try:
        vec = gym.make_vec(env_id, num_envs=num_envs, vectorization_mode=mode, **kwargs)
        vec.action_space.seed(0)
        obs, info = vec.reset(seed=list(range(num_envs)))
        result.gt_counts_at_reset = [int(c) for c in info["gt_count"]]
        for _ in range(steps):
            action = vec.action_space.sample()
            before = time.perf_counter()
            obs, rewards, terminated, truncated, info = vec.step(action)
            result.stepping_s += time.perf_counter() - before
            result.steps += 1
            result.episodes += int(np.sum(terminated | truncated))
            ok_obs = vec.observation_space.contains(obs) and _finite(obs)
            result.bad_observations += int(not ok_obs)
            result.bad_rewards += int(not np.all(np.isfinite(rewards)))
    except Exception as exc:  # noqa: BLE001 - the run records every failure
        result.errors.append(f"{type(exc).__name__}: {exc}")
    finally:
        if vec is not None:
            vec.close()
    result.elapsed_s = time.perf_counter() - start
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=200, help="vector steps per mode (>= 0)")
    parser.add_argument("--num-envs", type=int, default=2, help="sub-envs (>= 1)")
    parser.add_argument("--modes", nargs="+", default=["sync", "async"], choices=("sync", "async"))
    parser.add_argument("--json", default=None, help="write the figures here")
    args = parser.parse_args(argv)
    if args.steps < 0 or args.num_envs < 1:
        parser.error("--steps must be >= 0 and --num-envs >= 1")
    runs = [run_vector(mode, args.steps, args.num_envs) for mode in args.modes]
    figures: dict[str, Any] = {"runs": [asdict(run) | {"ok": run.ok} for run in runs]}
    by_mode = {run.mode: run for run in runs}
    if {"sync", "async"} <= set(by_mode) and by_mode["async"].stepping_s > 0:
        sync, parallel = by_mode["sync"], by_mode["async"]
        figures["speed_up"] = {
            "stepping": sync.stepping_s / parallel.stepping_s,
            "whole_run": sync.elapsed_s / parallel.elapsed_s,
        }
    text = json.dumps(figures, indent=2)
    print(text)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as out:
            out.write(text + "\n")
    return 0 if all(run.ok for run in runs) else 1


if __name__ == "__main__":
    sys.exit(main())
