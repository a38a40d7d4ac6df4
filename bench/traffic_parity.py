"""The vector traffic backend against highway-env's own step, from identical states.

    OMP_NUM_THREADS=1 python bench/traffic_parity.py --episodes 500 --json OUT
        [--steps 40] [--seed 0] [--timing-episodes 20] [--timing-steps 30] [--stalled 0]

1. Parity: episode ``e`` resets both backends (``TrafficConfig.traffic_backend``
   ``"highway-env"`` and ``"vector"``, default traffic otherwise, with
   ``--stalled`` stalled cars) from
   ``numpy.random.default_rng(seed + e)`` -- highway-env builds both initial
   states, so they start identical -- and drives ``--steps`` decisions of a
   fixed random policy (meta-actions uniform over the 5, drawn from
   ``default_rng([seed + e, 1])``, the same for both), stepping on after the
   ego crashes so that the crashed dynamics are compared too. Per episode: the
   largest position / speed difference of any vehicle at any step, whether
   every lane index agrees, and whether the lane-change events (step, vehicle
   id, from, to) and the ego's crash step are the same. An episode passes when
   positions agree within 1 cm, speeds within 0.01 m/s and all lanes agree.
2. Episode statistics, as the env would end the episode at the ego's first
   crash: crash rate, the ego's mean speed, the ego's and the others' lane
   changes. Each backend's mean, the difference and its standard error
   (unpaired, ``sqrt(var_a / n + var_b / n)``), and ``|difference| <= 2 SE``.
3. Timing (``--timing-episodes``): the traffic stage (``Traffic.step``, what
   ``MCFFDriveEnv`` times as ``"traffic"``) of both backends in one run, the
   same seeds and actions, alternating which backend runs first per episode;
   median and mean milliseconds per step and their ratio. The load average
   and the time of a 20-element numpy add are recorded beside them, since
   absolute times on a shared machine vary.

Prints a summary; ``--json`` writes every figure and per-episode row.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from detector.errors import ConfigError
from mcff_gym.world.traffic import Traffic, TrafficConfig, TrafficState

BACKENDS = ("highway-env", "vector")
POSITION_TOL_M = 0.01
SPEED_TOL_MPS = 0.01
N_ACTIONS = 5


def actions_for(seed: int, steps: int) -> list[int]:
    """The fixed random policy's meta-actions of one episode."""
    return [int(a) for a in np.random.default_rng([seed, 1]).integers(N_ACTIONS, size=steps)]


def run_episode(traffic: Traffic, seed: int, actions: list[int]) -> list[TrafficState]:
    """States from reset through every action (the traffic steps on after a crash)."""
    states = [traffic.reset(np.random.default_rng(seed))]
    for action in actions:
        states.append(traffic.step(action))
    return states


def lane_change_events(states: list[TrafficState]) -> list[tuple[int, int, int, int]]:
    """(step, vehicle id, from lane, to lane) of every change of lane index."""
    events = []
    for k in range(1, len(states)):
        before, after = states[k - 1], states[k]
        for row in np.flatnonzero(before.lane_index != after.lane_index):
            events.append(
                (k, int(after.ids[row]), int(before.lane_index[row]), int(after.lane_index[row]))
            )
    return events


def crash_step(states: list[TrafficState]) -> int | None:
    """First step at which the ego is crashed, ``None`` if never."""
    return next((k for k, s in enumerate(states) if s.crashed), None)


def episode_stats(states: list[TrafficState]) -> dict[str, float]:
    """Statistics of the episode as the env runs it: to the ego's first crash."""
    end = crash_step(states)
    states = states if end is None else states[: end + 1]
    events = lane_change_events(states)
    return {
        "crashed": float(end is not None),
        "ego_mean_speed_mps": float(np.mean([s.speed_mps[0] for s in states[1:]])),
        "ego_lane_changes": float(sum(1 for e in events if e[1] == 0)),
        "other_lane_changes": float(sum(1 for e in events if e[1] != 0)),
    }


def compare(a: list[TrafficState], b: list[TrafficState]) -> dict[str, Any]:
    """Per-episode agreement of two state sequences of the same episode."""
    same_shape = all(
        len(x) == len(y) and np.array_equal(x.ids, y.ids) for x, y in zip(a, b, strict=True)
    )
    if not same_shape:
        return {"same_vehicles": False, "passed": False}
    dpos = max(float(np.abs(x.position_m - y.position_m).max()) for x, y in zip(a, b, strict=True))
    dspeed = max(float(np.abs(x.speed_mps - y.speed_mps).max()) for x, y in zip(a, b, strict=True))
    lanes = all(np.array_equal(x.lane_index, y.lane_index) for x, y in zip(a, b, strict=True))
    return {
        "same_vehicles": True,
        "max_position_diff_m": dpos,
        "max_speed_diff_mps": dspeed,
        "lanes_agree": lanes,
        "lane_changes_agree": lane_change_events(a) == lane_change_events(b),
        "crash_agrees": crash_step(a) == crash_step(b),
        "passed": dpos <= POSITION_TOL_M and dspeed <= SPEED_TOL_MPS and lanes,
    }


def distribution_rows(stats: dict[str, list[dict[str, float]]]) -> dict[str, dict[str, float]]:
    """Mean of each statistic per backend, the difference and its standard error."""
    rows = {}
    for name in stats[BACKENDS[0]][0]:
        a = np.array([s[name] for s in stats[BACKENDS[0]]])
        b = np.array([s[name] for s in stats[BACKENDS[1]]])
        n = len(a)
        se = float(np.sqrt(a.var(ddof=1) / n + b.var(ddof=1) / n)) if n > 1 else float("nan")
        diff = float(b.mean() - a.mean())
        rows[name] = {
            BACKENDS[0]: float(a.mean()),
            BACKENDS[1]: float(b.mean()),
            "difference": diff,
            "standard_error": se,
            "within_2_se": bool(abs(diff) <= 2 * se) if se > 0 else diff == 0.0,
        }
    return rows


def numpy_add_us(repeats: int = 20000) -> float:
    """Microseconds of one 20-element numpy add: a gauge of the machine's speed now."""
    x = np.ones(20)
    t0 = time.perf_counter()
    for _ in range(repeats):
        np.add(x, x)
    return 1e6 * (time.perf_counter() - t0) / repeats


def timing(traffics: dict[str, Traffic], seed: int, episodes: int, steps: int) -> dict[str, Any]:
    """Per-step ``Traffic.step`` times of both backends, same seeds, alternated."""
    times: dict[str, list[float]] = {b: [] for b in BACKENDS}
    for e in range(episodes):
        actions = actions_for(seed + e, steps)
        for backend in BACKENDS if e % 2 == 0 else BACKENDS[::-1]:
            traffic = traffics[backend]
            traffic.reset(np.random.default_rng(seed + e))
            for action in actions:
                t0 = time.perf_counter()
                traffic.step(action)
                times[backend].append(1e3 * (time.perf_counter() - t0))
    rows: dict[str, Any] = {
        b: {"median_ms": float(np.median(v)), "mean_ms": float(np.mean(v)), "steps": len(v)}
        for b, v in times.items()
    }
    ref, new = rows[BACKENDS[0]], rows[BACKENDS[1]]
    rows["speedup_median"] = ref["median_ms"] / new["median_ms"]
    rows["speedup_mean"] = ref["mean_ms"] / new["mean_ms"]
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=500)
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--timing-episodes", type=int, default=20)
    parser.add_argument("--timing-steps", type=int, default=30)
    parser.add_argument(
        "--stalled", type=int, default=0, help="TrafficConfig.stalled_vehicles (default 0)"
    )
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    for name in ("episodes", "steps"):
        if getattr(args, name) < 1:
            parser.error(f"--{name} must be >= 1")
    try:
        configs = {
            b: TrafficConfig(traffic_backend=b, stalled_vehicles=args.stalled) for b in BACKENDS
        }
    except ConfigError as error:
        parser.error(str(error))

    traffics = {b: Traffic(configs[b]) for b in BACKENDS}
    rows: list[dict[str, Any]] = []
    stats: dict[str, list[dict[str, float]]] = {b: [] for b in BACKENDS}
    t_start = time.perf_counter()
    try:
        for e in range(args.episodes):
            seed = args.seed + e
            actions = actions_for(seed, args.steps)
            runs = {b: run_episode(traffics[b], seed, actions) for b in BACKENDS}
            for b in BACKENDS:
                stats[b].append(episode_stats(runs[b]))
            rows.append({"seed": seed, **compare(*runs.values())})
            if (e + 1) % 50 == 0:
                passed = sum(r["passed"] for r in rows)
                print(
                    f"{e + 1} episodes, {passed} pass, {time.perf_counter() - t_start:.0f} s",
                    flush=True,
                )
        timed = (
            timing(traffics, args.seed, args.timing_episodes, args.timing_steps)
            if args.timing_episodes > 0
            else None
        )
    finally:
        for traffic in traffics.values():
            traffic.close()

    def fraction(key: str, subset: list[dict[str, Any]]) -> float:
        return sum(bool(r.get(key, False)) for r in subset) / len(subset)

    first = rows[:200]
    summary: dict[str, Any] = {
        "command": " ".join(["python", "bench/traffic_parity.py", *(argv or sys.argv[1:])]),
        "episodes": args.episodes,
        "steps": args.steps,
        "seed": args.seed,
        "stalled_vehicles": args.stalled,
        "tolerances": {"position_m": POSITION_TOL_M, "speed_mps": SPEED_TOL_MPS},
        "parity_first_200": {
            k: fraction(k, first)
            for k in ("passed", "lanes_agree", "lane_changes_agree", "crash_agrees")
        }
        | {"episodes": len(first)},
        "parity_all": {
            k: fraction(k, rows)
            for k in ("passed", "lanes_agree", "lane_changes_agree", "crash_agrees")
        },
        "largest_position_diff_m": max(r.get("max_position_diff_m", np.inf) for r in rows),
        "largest_speed_diff_mps": max(r.get("max_speed_diff_mps", np.inf) for r in rows),
        "statistics": distribution_rows(stats),
        "timing": timed,
        "load_average": list(os.getloadavg()),
        "numpy_add_20_us": numpy_add_us(),
        "episode_rows": rows,
    }
    printable = {k: v for k, v in summary.items() if k != "episode_rows"}
    print(json.dumps(printable, indent=2))
    if args.json is not None:
        args.json.write_text(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
