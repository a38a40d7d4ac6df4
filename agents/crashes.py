"""Why an agent crashed: replay an evaluation's crashed episodes and check what it saw.

``mcff agent eval`` says how often a policy crashes; this says whether, before
each crash, the vehicle ahead was in the observation at all. Uncertainty
features can only make an agent careful about objects the detector reports:
a car the detector misses has no bounds to widen.

Every decision step of a replayed episode gives a :class:`StepTrace` (ego
frame, x forward, y left, metres): the nearest ground-truth vehicle ahead in
the ego's corridor (``info["gt_boxes"]`` centres with ``x > 0`` and
``|y| < corridor_half_width_m``) and the nearest valid observation slot in the
same corridor. The vehicle ahead counts as *seen* when an observed object lies
in the corridor within ``match_m`` of its true distance. Each crash gets one
``cause``:

- ``"seen"``: the vehicle ahead was seen at each of the last ``lookback``
  decision steps (the agent had it in view and still hit something);
- ``"missed"``: it was in the corridor but not seen at one of them or more
  (a perception failure: absent, or reported in another lane or far off);
- ``"none_ahead"``: nothing was ahead in the corridor at the last decision
  (a crash while changing lanes, or hit from the side or behind).

The replays run the evaluation's own env arguments and episode seeds (and its
actions: a sampled evaluation is replayed with the same draws), so the policy
crashes again; ``replayed`` records whether it did (a
different renderer or detector can change an episode).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from agents.evaluate import ENV_ID, Policy, run_episode
from agents.policies.sampled import sampled
from detector.errors import ConfigError
from mcff_gym.observation import (
    DX_SCALE_M,
    DY_SCALE_M,
    MAX_HALF_WIDTH_M,
    OBJ_DX,
    OBJ_DY,
    OBJ_MAU,
)

CAUSES = ("seen", "missed", "none_ahead")
"""The crash causes of :func:`classify_crash`, in report order."""


@dataclass(frozen=True)
class CrashConfig:
    """How crashes are classified."""

    lookback: int = 3
    """Decision steps before the crash that must all have seen the vehicle ahead, >= 1.
    Three at the default 1 Hz: from 30 m/s two SLOWER decisions bring the ego to
    about 20 m/s (30 -> 26 -> 21 in the replays), a typical leader's speed, so a
    car seen for fewer decisions was seen too late to brake for."""
    match_m: float = 5.0
    """Largest gap between an observed and the true distance ahead that counts as seen, m, > 0."""
    corridor_half_width_m: float = 2.0
    """Half width of the ego's corridor, m, > 0 (half of highway-env's 4 m lane)."""

    def __post_init__(self) -> None:
        lookback = self.lookback
        if isinstance(lookback, bool) or not isinstance(lookback, int) or lookback < 1:
            raise ConfigError(
                f"CrashConfig.lookback must be an integer >= 1, got {self.lookback!r}"
            )
        for name in ("match_m", "corridor_half_width_m"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ConfigError(f"CrashConfig.{name} must be finite and > 0, got {value!r}")


@dataclass(frozen=True)
class StepTrace:
    """One decision step: what was ahead, what the agent saw there, what it did."""

    step: int
    weather: str
    severity: float
    lidar_points: int | None
    """LiDAR returns of the frame (``info["lidar_points"]``); None when none are simulated."""
    speed_mps: float
    action: int
    """The discrete meta-action taken (-1 for continuous actions)."""
    gt_ahead_m: float
    """True distance (centre x) of the nearest vehicle ahead in the corridor; inf if none."""
    observed_ahead_m: float
    """Nearest observed object in the corridor; inf if none."""
    seen: bool
    """An observed object in the corridor within ``match_m`` of ``gt_ahead_m``."""
    seen_mau_m: float
    """The MAU the observation gave that object (0 when blind or oracle); NaN if not seen."""


def nearest_ahead(xy_m: np.ndarray, half_width_m: float) -> tuple[float, int]:
    """(N, 2) ego-frame centres -> (x of the nearest with x > 0 and |y| < half width, its row).

    ``(inf, -1)`` when none lies in the corridor.
    """
    xy = np.asarray(xy_m, dtype=np.float64).reshape(-1, 2)
    inside = np.flatnonzero((xy[:, 0] > 0) & (np.abs(xy[:, 1]) < half_width_m))
    if len(inside) == 0:
        return math.inf, -1
    row = int(inside[np.argmin(xy[inside, 0])])
    return float(xy[row, 0]), row


def observed_objects(observation: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The valid slots of an observation -> ((N, 2) ego-frame centres in m, (N,) MAU in m)."""
    objects = np.asarray(observation["objects"], dtype=np.float64)
    valid = np.asarray(observation["mask"]) > 0
    rows = objects[valid]
    xy = np.c_[rows[:, OBJ_DX] * DX_SCALE_M, rows[:, OBJ_DY] * DY_SCALE_M]
    return xy, rows[:, OBJ_MAU] * MAX_HALF_WIDTH_M


def trace_step(
    step: int,
    observation: dict[str, np.ndarray],
    info: dict[str, Any],
    action: int,
    config: CrashConfig,
) -> StepTrace:
    """The :class:`StepTrace` of one observation and its ``info`` (module docstring)."""
    half = config.corridor_half_width_m
    gt_ahead, _ = nearest_ahead(np.asarray(info["gt_boxes"])[:, :2], half)
    xy, mau = observed_objects(observation)
    observed_ahead, _ = nearest_ahead(xy, half)
    in_corridor = (xy[:, 0] > 0) & (np.abs(xy[:, 1]) < half)
    near = in_corridor & (np.abs(xy[:, 0] - gt_ahead) < config.match_m)
    seen = bool(near.any()) and math.isfinite(gt_ahead)
    seen_mau = float(mau[near][np.argmin(np.abs(xy[near, 0] - gt_ahead))]) if seen else math.nan
    points = info.get("lidar_points")
    return StepTrace(
        step=step,
        weather=str(info["weather"]),
        severity=float(info["severity"]),
        lidar_points=None if points is None else int(points),
        speed_mps=float(info["speed_mps"]),
        action=action,
        gt_ahead_m=gt_ahead,
        observed_ahead_m=observed_ahead,
        seen=seen,
        seen_mau_m=seen_mau,
    )


def classify_crash(traces: Sequence[StepTrace], lookback: int) -> tuple[str, int]:
    """A crashed episode's decision steps -> (cause in ``CAUSES``, steps seen in a row at the end).

    ``traces`` in order, the last being the decision that preceded the crash.
    """
    if not traces:
        raise ValueError("a crash needs at least one decision step")
    streak = 0
    for trace in reversed(traces):
        if not trace.seen:
            break
        streak += 1
    if not math.isfinite(traces[-1].gt_ahead_m):
        return "none_ahead", streak
    window = traces[-lookback:]
    missed = any(math.isfinite(t.gt_ahead_m) and not t.seen for t in window)
    return ("missed" if missed else "seen"), streak


def replay(
    env: Any, policy: Policy, seed: int, config: CrashConfig
) -> tuple[list[StepTrace], bool]:
    """Run one episode of ``env`` with ``policy`` (as ``run_episode``) -> (its traces, crashed)."""
    traces: list[StepTrace] = []

    def observe(observation: dict[str, Any], info: dict[str, Any], action: Any) -> None:
        discrete = np.ndim(action) == 0
        step_action = int(action) if discrete else -1
        traces.append(trace_step(len(traces), observation, info, step_action, config))

    stats = run_episode(env, policy, seed, observer=observe)
    return traces, stats.crashed


def crash_causes(
    policy: Policy,
    report: dict[str, Any],
    config: CrashConfig | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Replay every crashed episode of an ``mcff agent eval`` report with ``policy``.

    Returns a JSON-ready dict: ``"crashes"`` (one row per crash: preset, seed,
    cause, the decisions in a row that saw the vehicle ahead up to the crash and
    its true distance at the first of them, ``replayed``, and the last
    ``lookback + 2`` traces) and ``"summary"`` (counts by cause, and by weather and cause).
    ``progress(done, total)`` after each replay, if given.
    """
    import gymnasium as gym

    config = CrashConfig() if config is None else config
    presets = report.get("presets")
    if not isinstance(presets, dict) or not presets:
        raise ValueError("the evaluation report has no 'presets': not an mcff agent eval JSON")
    # Reports from before sampled evaluation existed carry no "actions": deterministic.
    actions = report.get("actions", "deterministic")
    if actions == "sampled":
        policy = sampled(policy)
    elif actions != "deterministic":
        raise ValueError(
            f"the report's 'actions' must be 'deterministic' or 'sampled', got {actions!r}"
        )
    todo = [
        (preset, int(e["seed"]))
        for preset, entry in presets.items()
        for e in entry.get("episodes", [])
        if e["crashed"]
    ]
    rows: list[dict[str, Any]] = []
    envs: dict[str, Any] = {}
    try:
        for index, (preset, seed) in enumerate(todo):
            if preset not in envs:
                envs[preset] = gym.make(
                    ENV_ID,
                    perception=report["perception"],
                    weather=preset,
                    **report.get("env_kwargs", {}),
                )
            traces, crashed = replay(envs[preset], policy, seed, config)
            cause, streak = classify_crash(traces, config.lookback)
            last = traces[-1]
            seen_from = traces[-streak].gt_ahead_m if streak else None
            rows.append(
                {
                    "preset": preset,
                    "seed": seed,
                    "weather": last.weather,
                    "severity": last.severity,
                    "lidar_points": last.lidar_points,
                    "cause": cause,
                    "seen_steps": streak,
                    "seen_from_m": seen_from,
                    "replayed": crashed,
                    "steps": len(traces),
                    "trace": [asdict(t) for t in traces[-(config.lookback + 2) :]],
                }
            )
            if progress is not None:
                progress(index + 1, len(todo))
    finally:
        for env in envs.values():
            env.close()
    return {
        "policy": report.get("policy"),
        "perception": report.get("perception"),
        "seed": report.get("seed"),
        "config": asdict(config),
        "crashes": rows,
        "summary": summarize_causes(rows),
    }


def summarize_causes(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Counts of :func:`crash_causes` rows: total, not replayed, by cause, by weather and cause."""
    by_weather: dict[str, dict[str, int]] = {}
    for row in rows:
        counts = by_weather.setdefault(row["weather"], dict.fromkeys(CAUSES, 0))
        counts[row["cause"]] += 1
    causes = Counter(row["cause"] for row in rows)
    return {
        "crashes": len(rows),
        "not_replayed": sum(not row["replayed"] for row in rows),
        "by_cause": {cause: causes.get(cause, 0) for cause in CAUSES},
        "by_weather": dict(sorted(by_weather.items())),
    }


def causes_table(results: Sequence[dict[str, Any]]) -> str:
    """Markdown: one row per :func:`crash_causes` result, crashes by cause and by weather."""
    weathers = sorted({w for r in results for w in r["summary"]["by_weather"]})
    header = ["policy", "crashes", *CAUSES, "not replayed", *weathers]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for result in results:
        summary = result["summary"]
        cells = [str(result["policy"]), str(summary["crashes"])]
        cells += [str(summary["by_cause"][c]) for c in CAUSES]
        cells.append(str(summary["not_replayed"]))
        for weather in weathers:
            counts = summary["by_weather"].get(weather, dict.fromkeys(CAUSES, 0))
            cells.append("/".join(str(counts[c]) for c in CAUSES))
        lines.append("| " + " | ".join(cells) + " |")
    note = "Weather columns: crashes seen / missed / none_ahead (agents.crashes)."
    return "\n".join(lines) + f"\n\n{note}\n"


__all__ = [
    "CAUSES",
    "CrashConfig",
    "StepTrace",
    "causes_table",
    "classify_crash",
    "crash_causes",
    "nearest_ahead",
    "observed_objects",
    "replay",
    "summarize_causes",
    "trace_step",
]
