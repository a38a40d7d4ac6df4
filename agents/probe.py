"""The intervention probe, ``mcff agent probe``: does a policy slow down when its bounds widen?

A policy drives ``episodes`` episodes of MCFFDrive-v0 and every observation
it met is kept. Each one is then shown to the policy again, as observed and
edited (``EDITS``):

- ``widths x2``, ``widths x4``: every width feature (the objects'
  ``WIDTH_FEATURES``, half-widths per ego axis and MAU, and the scene's mean
  MAU, all metres / ``MAX_HALF_WIDTH_M``) times the factor, clipped to [0, 1]
  (:func:`widened`): what wider conformal bounds would read;
- ``clear x0.5``, ``clear x0.25``: the per-lane certified clear range
  (``"clear_range"``, metres / ``CLEAR_RANGE_HORIZON_M``) times the factor
  (:func:`clear_range_scaled`): what a shorter certified range would read.

For each edit the probe reports, as means over the frames, the caution
``P(SLOWER) - P(FASTER)`` (:func:`caution`), its change from observed, and
the commanded speed change: the expected change of the target speed, in m/s,
implied by the action distribution (:func:`speed_steps`,
:func:`commanded_speed_change`), as the edit's value minus the observed
value. A verdict per ordered pair of edits (``ORDERED_PAIRS``) says whether
the caution rises with each stronger edit: observed < weaker < stronger,
strictly (:func:`rises`). The action indices and the target speeds are read
from the env's highway-env ``DiscreteMetaAction``, not assumed.

A policy whose observation space lacks ``"clear_range"`` (the shipped one
predates it) is shown the edited frames too, but cut to its own keys
(``agents.evaluate.policy_observation``), so the clear-range edits cannot
change its answer: the report says so (``observes``) rather than hide them.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from agents.evaluate import (
    ENV_ID,
    LoadedPolicy,
    Policy,
    check_policy_fits,
    episode_seeds,
    load_policy,
    policy_observation,
    run_episode,
)
from agents.policies.sampled import action_distribution, actor_critic_policy
from detector.errors import ConfigError, PolicyError
from mcff_gym import PERCEPTION_MODES
from mcff_gym.observation import EGO_SPEED, MAX_SPEED_MPS, SCENE_MAU, WIDTH_FEATURES
from mcff_gym.world.vector_traffic import speed_index

ActionProbs = Callable[[dict[str, np.ndarray]], np.ndarray]
"""Batched observation dict (B, ...) -> (B, A) action probabilities."""

OBSERVED = "observed"


@dataclass(frozen=True)
class Edit:
    """One intervention: ``key`` ``"widths"`` or ``"clear_range"`` times ``factor``."""

    name: str
    key: str | None
    """None for the observation as observed."""
    factor: float = 1.0


EDITS: tuple[Edit, ...] = (
    Edit(OBSERVED, None),
    Edit("widths x2", "widths", 2.0),
    Edit("widths x4", "widths", 4.0),
    Edit("clear x0.5", "clear_range", 0.5),
    Edit("clear x0.25", "clear_range", 0.25),
)
"""The probe's edits, in report order."""

ORDERED_PAIRS: dict[str, tuple[str, str]] = {
    "widths x2 < x4": ("widths x2", "widths x4"),
    "clear x0.5 < x0.25": ("clear x0.5", "clear x0.25"),
}
"""Verdict name -> (weaker edit, stronger edit)."""

_CHUNK = 4096
"""Frames per policy call: bounds the memory of one forward pass."""


# --- edits -------------------------------------------------------------------


def _check_factor(factor: float) -> None:
    if not (np.isfinite(factor) and factor >= 0.0):
        raise ValueError(f"factor must be finite and >= 0, got {factor!r}")


def widened(observations: dict[str, np.ndarray], factor: float) -> dict[str, np.ndarray]:
    """A copy of a batched observation with every width feature times ``factor``, clipped to 1.

    ``objects`` (B, K, 14) columns ``WIDTH_FEATURES`` and ``scene`` (B, 3)
    entry ``SCENE_MAU``; invalid slots stay 0, since they hold zeros. The
    other entries are shared, not copied.
    """
    _check_factor(factor)
    objects = np.array(observations["objects"], copy=True)
    scene = np.array(observations["scene"], copy=True)
    widths = list(WIDTH_FEATURES)
    objects[..., widths] = np.clip(objects[..., widths] * factor, 0.0, 1.0)
    scene[..., SCENE_MAU] = np.clip(scene[..., SCENE_MAU] * factor, 0.0, 1.0)
    return {**observations, "objects": objects, "scene": scene}


def clear_range_scaled(observations: dict[str, np.ndarray], factor: float) -> dict[str, np.ndarray]:
    """A copy of an observation with ``clear_range`` (..., 5) times ``factor``, clipped to [0, 1].

    The other entries are shared, not copied; an observation without
    ``"clear_range"`` raises ValueError (there is nothing to edit).
    """
    _check_factor(factor)
    if "clear_range" not in observations:
        raise ValueError("the observation has no 'clear_range' to edit")
    clear = np.clip(np.asarray(observations["clear_range"]) * factor, 0.0, 1.0)
    dtype = np.asarray(observations["clear_range"]).dtype
    return {**observations, "clear_range": clear.astype(dtype)}


def edited(observations: dict[str, np.ndarray], edit: Edit) -> dict[str, np.ndarray]:
    """``observations`` with ``edit`` applied (unchanged, the same dict, for the observed one)."""
    if edit.key is None:
        return observations
    if edit.key == "widths":
        return widened(observations, edit.factor)
    if edit.key == "clear_range":
        return clear_range_scaled(observations, edit.factor)
    raise ValueError(f"edit key must be None, 'widths' or 'clear_range', got {edit.key!r}")


# --- what the answers mean ---------------------------------------------------


def caution(probs: np.ndarray, actions: Mapping[int, str]) -> np.ndarray:
    """(B,) ``P(SLOWER) - P(FASTER)`` of (B, A) action probabilities; ``actions`` index -> name."""
    index = {name: i for i, name in actions.items()}
    probs = np.asarray(probs, dtype=np.float64)
    return probs[:, index["SLOWER"]] - probs[:, index["FASTER"]]


def speed_steps(
    actions: Mapping[int, str], target_speeds: Sequence[float], speeds_mps: np.ndarray
) -> np.ndarray:
    """(B, A) change of the target speed, m/s, that each action commands at each frame.

    As highway-env's ``MDPVehicle.act``: FASTER (SLOWER) sets the target to
    the next (previous) entry of ``target_speeds`` from the index nearest the
    ego's speed, ``round((v - s_0) / (s_last - s_0) * (n - 1))`` clipped to
    the list, so at the list's ends the step is 0. The change is taken from
    that entry; the other actions (lane changes, IDLE) keep the target: 0.
    ``speeds_mps`` (B,) the ego's speed.
    """
    speeds = np.asarray(target_speeds, dtype=np.float64).reshape(-1)
    v = np.asarray(speeds_mps, dtype=np.float64).reshape(-1)
    n = len(speeds)
    if n < 2 or np.any(np.diff(speeds) <= 0):
        raise ValueError(f"target_speeds must be >= 2 increasing speeds, got {speeds.tolist()}")
    at = speed_index(v, speeds)
    steps = np.zeros((len(v), len(actions)))
    for i, name in actions.items():
        if name == "FASTER":
            steps[:, i] = speeds[np.minimum(at + 1, n - 1)] - speeds[at]
        elif name == "SLOWER":
            steps[:, i] = speeds[np.maximum(at - 1, 0)] - speeds[at]
    return steps


def commanded_speed_change(probs: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """(B,) expected target-speed change, m/s: ``sum_a P(a) * step(a)`` per frame.

    ``probs`` (B, A) action probabilities; ``steps`` (B, A) or (A,) m/s per
    action (:func:`speed_steps`).
    """
    probs = np.asarray(probs, dtype=np.float64)
    return np.sum(probs * np.broadcast_to(np.asarray(steps, dtype=np.float64), probs.shape), axis=1)


def rises(cautions: Mapping[str, float], weaker: str, stronger: str) -> bool:
    """Whether the caution rises with each stronger edit: observed < ``weaker`` < ``stronger``."""
    return bool(cautions[OBSERVED] < cautions[weaker] < cautions[stronger])


# --- asking a policy ---------------------------------------------------------


def stack_observations(observations: Sequence[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """A list of unbatched observation dicts -> one batched dict (B, ...) per key."""
    if not observations:
        raise ValueError("no observations to stack")
    return {key: np.stack([o[key] for o in observations]) for key in observations[0]}


def sb3_action_probs(model: Any) -> ActionProbs:
    """``ActionProbs`` of an SB3 model with a categorical policy (PPO, A2C on discrete actions).

    The observations are cut to the keys of the model's observation space
    first (``policy_observation``): an older policy is asked with what it
    knows. DQN has no action distribution (its greedy action is a point mass)
    and SAC acts continuously: both are refused with a ValueError.
    """
    import torch

    policy = actor_critic_policy(model)

    def probs(observations: dict[str, np.ndarray]) -> np.ndarray:
        shown = policy_observation(model, observations)
        n = len(np.asarray(shown["mask"]))
        out = []
        for start in range(0, max(n, 1), _CHUNK):
            chunk = {k: np.asarray(v)[start : start + _CHUNK] for k, v in shown.items()}
            distribution = action_distribution(policy, chunk)
            if not isinstance(distribution, torch.distributions.Categorical):
                raise ValueError(f"the policy's actions are not categorical: {type(distribution)}")
            out.append(distribution.probs.cpu().numpy())
        return np.concatenate(out)

    return probs


@dataclass(frozen=True)
class ProbedPolicy:
    """A policy the probe can ask: its action probabilities and what it observes."""

    loaded: LoadedPolicy
    action_probs: ActionProbs
    observes_clear_range: bool


def load_probed_policy(spec: str, algo: str = "auto") -> ProbedPolicy:
    """An SB3 actor-critic policy with Discrete actions by ``mcff agent eval --policy`` name.

    Raises :class:`PolicyError` (one line, naming the policy) for a missing
    file, a file that is no SB3 model, a built-in without a distribution
    (the rule, the constants), DQN, or a non-Discrete action space.
    """
    from gymnasium import spaces

    try:
        loaded = load_policy(spec, algo)
    except FileNotFoundError as exc:
        raise PolicyError(str(exc)) from None
    model = loaded.policy
    action_space = getattr(model, "action_space", None)
    if action_space is None:
        raise PolicyError(
            f"policy {spec!r} has no action distribution to probe: give an SB3 PPO zip or default"
        )
    if not isinstance(action_space, spaces.Discrete):
        raise PolicyError(
            f"policy {loaded.label} acts in {action_space}: the probe needs Discrete "
            "(meta-action) probabilities"
        )
    try:
        probs = sb3_action_probs(model)
    except ValueError as exc:
        raise PolicyError(f"policy {loaded.label}: {exc}") from None
    space = getattr(model, "observation_space", None)
    observes = isinstance(space, spaces.Dict) and "clear_range" in space.spaces
    return ProbedPolicy(loaded, probs, observes)


# --- the replay --------------------------------------------------------------


@dataclass(frozen=True)
class ProbeConfig:
    """What ``replay`` drives."""

    weather: str = "mix"
    """A preset of ``mcff_gym.sensing.degradation.PRESET_NAMES``."""
    episodes: int = 5
    """Episodes, >= 1."""
    seed: int = 0
    """Root seed of the episode seeds (``episode_seeds``), >= 0."""
    perception: str = "mcff"
    """``"mcff"``, ``"blind"`` or ``"oracle"``."""
    max_steps: int | None = None
    """Decisions per episode at most, >= 1 (None: the whole episode)."""
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    """Further ``gym.make`` keyword arguments; not ``weather``, ``perception``, ``action_type``."""

    def __post_init__(self) -> None:
        from mcff_gym.sensing.degradation import PRESET_NAMES

        if self.weather not in PRESET_NAMES:
            raise ConfigError(f"weather: {self.weather!r} is not one of {PRESET_NAMES}")
        if type(self.episodes) is not int or self.episodes < 1:
            raise ConfigError(f"episodes must be an integer >= 1, got {self.episodes!r}")
        if type(self.seed) is not int or self.seed < 0:
            raise ConfigError(f"seed must be an integer >= 0, got {self.seed!r}")
        if self.perception not in PERCEPTION_MODES:
            raise ConfigError(
                f"perception must be one of {PERCEPTION_MODES}, got {self.perception!r}"
            )
        if self.max_steps is not None and (type(self.max_steps) is not int or self.max_steps < 1):
            raise ConfigError(f"max_steps must be None or an integer >= 1, got {self.max_steps!r}")
        for key in ("weather", "perception"):
            if key in self.env_kwargs:
                raise ConfigError(f"env_kwargs must not set {key!r}: it has its own field")
        if self.env_kwargs.get("action_type", "discrete") != "discrete":
            raise ConfigError(
                "env_kwargs: the probe needs action_type='discrete' (meta-action probabilities), "
                f"got {self.env_kwargs['action_type']!r}"
            )


@dataclass(frozen=True)
class Replay:
    """Every observation a replay met, batched, with what the actions mean."""

    observations: dict[str, np.ndarray]
    """(B, ...) per key, as the env gave them (all keys, before any cut)."""
    weathers: np.ndarray
    """(B,) str, the preset in force at each frame."""
    actions: dict[int, str]
    """The env's meta-actions by index (highway-env's ``DiscreteMetaAction.actions``)."""
    target_speeds_mps: tuple[float, ...]
    """The action type's ``target_speeds``."""


def discrete_action_type(env: Any) -> Any:
    """The highway-env ``DiscreteMetaAction`` behind an MCFFDrive env; ConfigError otherwise."""
    from highway_env.envs.common.action import DiscreteMetaAction

    # The traffic's highway-env env holds the action type: the one source of both
    # the index -> name map and the target speeds the ego's MDPVehicle steps along.
    traffic = getattr(env.unwrapped, "traffic", None)
    action_type = getattr(traffic, "action_type", None)
    if not isinstance(action_type, DiscreteMetaAction):
        raise ConfigError(
            f"the probe needs highway-env's DiscreteMetaAction, the env has {type(action_type)}"
        )
    return action_type


def replay(
    policy: Policy,
    config: ProbeConfig,
    label: str = "policy",
    progress: Callable[[int, int], None] | None = None,
) -> Replay:
    """Drive ``config.episodes`` episodes with ``policy`` and keep every observation it met.

    The episodes are reset with ``episode_seeds(config.seed, episodes)``;
    ``progress(done, total)`` after each. Raises ``PolicyError`` before the
    first episode when the policy does not fit the env's observation space.
    """
    import gymnasium as gym

    seeds = episode_seeds(config.seed, config.episodes)
    env = gym.make(
        ENV_ID, perception=config.perception, weather=config.weather, **config.env_kwargs
    )
    observations: list[dict[str, np.ndarray]] = []
    weathers: list[str] = []

    def keep(observation: dict[str, Any], info: dict[str, Any], _action: Any) -> None:
        observations.append({k: np.asarray(v) for k, v in observation.items()})
        weathers.append(str(info["weather"]))

    try:
        check_policy_fits(policy, env, label)
        action_type = discrete_action_type(env)
        for done, seed in enumerate(seeds, start=1):
            run_episode(env, policy, seed, observer=keep, max_steps=config.max_steps)
            if progress is not None:
                progress(done, len(seeds))
    finally:
        env.close()
    return Replay(
        observations=stack_observations(observations),
        weathers=np.array(weathers),
        actions=dict(action_type.actions),
        target_speeds_mps=tuple(float(s) for s in action_type.target_speeds),
    )


# --- the probe ---------------------------------------------------------------


def probe_frames(
    action_probs: ActionProbs,
    observations: dict[str, np.ndarray],
    actions: Mapping[int, str],
    target_speeds: Sequence[float],
    edits: Sequence[Edit] = EDITS,
) -> dict[str, Any]:
    """Per edit the mean caution and commanded speed change over a batch, and the verdicts.

    ``observations`` batched (B, ...), B >= 1; ``edits`` start with the
    observed one. Returns ``{"frames", "edits": {name: {"probs" (A,),
    "caution", "caution_change", "speed_change_mps", "speed_change_vs_observed_mps"}},
    "verdicts": {name: bool}}`` (``ORDERED_PAIRS`` whose edits are all given).
    """
    if not edits or edits[0].key is not None:
        raise ValueError("edits must start with the observed one (key None)")
    n = len(np.asarray(observations["mask"]))
    if n < 1:
        raise ValueError("observations must be a non-empty batch")
    ego_speed = np.asarray(observations["ego"])[:, EGO_SPEED] * MAX_SPEED_MPS
    steps = speed_steps(actions, target_speeds, ego_speed)
    rows: dict[str, dict[str, Any]] = {}
    for edit in edits:
        probs = np.asarray(action_probs(edited(observations, edit)), dtype=np.float64)
        if probs.shape != (n, len(actions)):
            raise ValueError(f"action_probs must return ({n}, {len(actions)}), got {probs.shape}")
        rows[edit.name] = {
            "probs": probs.mean(axis=0).tolist(),
            "caution": float(caution(probs, actions).mean()),
            "speed_change_mps": float(commanded_speed_change(probs, steps).mean()),
        }
    base = rows[edits[0].name]
    for row in rows.values():
        row["caution_change"] = row["caution"] - base["caution"]
        row["speed_change_vs_observed_mps"] = row["speed_change_mps"] - base["speed_change_mps"]
    cautions = {name: row["caution"] for name, row in rows.items()}
    verdicts = {
        name: rises(cautions, weaker, stronger)
        for name, (weaker, stronger) in ORDERED_PAIRS.items()
        if weaker in rows and stronger in rows
    }
    return {"frames": n, "edits": rows, "verdicts": verdicts}


def probe_report(probed: ProbedPolicy, data: Replay, config: ProbeConfig) -> dict[str, Any]:
    """The JSON-ready report: all frames, then each weather met, and the run's settings."""

    def on(keep: np.ndarray) -> dict[str, Any]:
        frames = {k: v[keep] for k, v in data.observations.items()}
        return probe_frames(probed.action_probs, frames, data.actions, data.target_speeds_mps)

    weathers = sorted(set(data.weathers.tolist()))
    return {
        "policy": probed.loaded.label,
        "observes": {"widths": True, "clear_range": probed.observes_clear_range},
        "perception": config.perception,
        "weather": config.weather,
        "seed": config.seed,
        "episodes": config.episodes,
        "episode_seeds": episode_seeds(config.seed, config.episodes),
        "max_steps": config.max_steps,
        "env_kwargs": config.env_kwargs,
        "actions": [data.actions[i] for i in sorted(data.actions)],
        "target_speeds_mps": list(data.target_speeds_mps),
        "edits": [e.name for e in EDITS],
        "verdicts": {name: list(pair) for name, pair in ORDERED_PAIRS.items()},
        "all": on(np.ones(len(data.weathers), dtype=bool)),
        "by_weather": {w: on(data.weathers == w) for w in weathers},
    }


def _label(text: str, edit: str, observes: Mapping[str, bool]) -> str:
    """``text`` as a table row's label, marked when the policy does not observe what
    the edit ``edit`` (an ``EDITS`` name) changes."""
    key = next(e.key for e in EDITS if e.name == edit)
    return text if key is None or observes.get(key, True) else f"{text} (not observed)"


def probe_table(report: dict[str, Any]) -> str:
    """Markdown: one row per edit over all frames, then the verdicts (all frames, per weather)."""
    observes = report["observes"]
    entry = report["all"]
    header = [
        "edit",
        "P(SLOWER)-P(FASTER)",
        "change",
        "commanded speed change (m/s)",
        "change (m/s)",
    ]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for name, row in entry["edits"].items():
        cells = [
            _label(name, name, observes),
            f"{row['caution']:.4f}",
            f"{row['caution_change']:+.4f}",
            f"{row['speed_change_mps']:+.3f}",
            f"{row['speed_change_vs_observed_mps']:+.3f}",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    groups = [("all", entry), *report["by_weather"].items()]
    verdict_header = ["caution rises", *(f"{g} ({e['frames']})" for g, e in groups)]
    lines += ["", "| " + " | ".join(verdict_header) + " |", "|" + "---|" * len(verdict_header)]
    for name, (weaker, _) in ORDERED_PAIRS.items():
        cells = [
            _label(name, weaker, observes),
            *("yes" if e["verdicts"][name] else "no" for _, e in groups),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    note = (
        f"{entry['frames']} frames of {report['episodes']} episodes (policy {report['policy']}, "
        f"weather {report['weather']}, perception {report['perception']}, seed {report['seed']}); "
        "caution rises: observed < weaker < stronger edit, strictly."
    )
    if not observes["clear_range"]:
        note += " The policy does not observe clear_range: its clear edits cannot move it."
    return "\n".join(lines) + f"\n\n{note}\n"


__all__ = [
    "EDITS",
    "OBSERVED",
    "ORDERED_PAIRS",
    "ActionProbs",
    "Edit",
    "ProbeConfig",
    "ProbedPolicy",
    "Replay",
    "caution",
    "clear_range_scaled",
    "commanded_speed_change",
    "discrete_action_type",
    "edited",
    "load_probed_policy",
    "probe_frames",
    "probe_report",
    "probe_table",
    "replay",
    "rises",
    "sb3_action_probs",
    "speed_steps",
    "stack_observations",
    "widened",
]
