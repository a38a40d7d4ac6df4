"""Policy evaluation on MCFFDrive with 95% confidence intervals: ``mcff agent eval``.

Per weather preset, ``episodes`` episodes are run with the same episode seeds
for every policy (common random numbers, so that two policies meet the same
traffic), and each metric is reported with a confidence interval:

| metric | per episode | interval |
|---|---|---|
| ``collision_rate`` | 1 if the episode ended in a crash | Wilson score (binomial over episodes) |
| ``cost_rate`` | fraction of steps with ``info["cost"] > 0`` | Student t over episodes |
| ``mean_speed_mps`` | mean of ``info["speed_mps"]`` over steps | Student t |
| ``return`` | sum of rewards | Student t |
| ``min_ttc_s`` | min of ``info["ttc_s"]``, capped at ``TTC_CAP_S`` | Student t |
| ``progress_m`` | ``info["progress_m"]`` at the episode's end | Student t |

The cost rate is averaged per episode, not pooled over steps, because steps
within an episode are strongly correlated and a binomial interval over steps
would be far too narrow. Episodes are independent, so the t interval over
episode means is the honest one. A t interval is cut to the values its metric
can take (``SUPPORT``: a cost rate of 2 % over 50 episodes must not report a
negative lower bound). With one episode a t interval is undefined and its
bounds are written as null.

A policy is anything with SB3's ``predict(obs, state, episode_start,
deterministic) -> (action, state)``. With a fixed seed the output is
reproducible: the env is reset with seeds drawn from ``seed``, and policies are
run deterministically, or with ``stochastic`` their actions are drawn as in
training by :class:`agents.policies.sampled.SampledPolicy` from a generator
reseeded with each episode's seed.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import zipfile
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from statistics import NormalDist
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from detector.errors import ConfigError, PolicyError
from mcff_gym import PERCEPTION_MODES

if TYPE_CHECKING:
    from agents.policies.rule import CautiousRuleConfig

ENV_ID = "mcff_gym:MCFFDrive-v0"
"""Gymnasium id with the module prefix, so that the env registers in any process."""

TTC_CAP_S = 60.0
"""Time-to-collision values above this (and inf: nothing ahead) count as this, so means exist."""

SUPPORT = {"cost_rate": (0.0, 1.0), "min_ttc_s": (0.0, TTC_CAP_S)}
"""The values a per-episode metric can take; its t interval is cut to them."""

CHECKPOINTS = Path(__file__).resolve().parent / "checkpoints"
"""Where the shipped policies live, each ``NAME.zip`` with its manifest ``NAME.json``."""

SHIPPED_POLICIES: dict[str, Path] = {
    "default": CHECKPOINTS / "ppo_default.zip",
    "blind-twin": CHECKPOINTS / "ppo_blind_twin.zip",
}
"""The shipped policies by ``--policy`` name: the default (MCFF perception with the
certified clear range) and its blind twin (same recipe and seed, uncertainty hidden)."""

BUILTIN_POLICIES = (*SHIPPED_POLICIES, "cautious-rule", "idle", "slower")
"""Names ``load_policy`` accepts besides a path to an SB3 ``.zip``."""

METRICS = ("collision_rate", "cost_rate", "mean_speed_mps", "return", "min_ttc_s", "progress_m")
"""The reported metrics, in table order."""


class Policy(Protocol):
    def predict(
        self,
        observation: Any,
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = True,
    ) -> tuple[Any, Any]: ...


# --- confidence intervals ---------------------------------------------------


def _check_confidence(confidence: float) -> None:
    if not 0.0 < confidence < 1.0:
        raise ConfigError(f"confidence must be in (0, 1), got {confidence}")


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion ``successes / n``.

    ``(p + z^2/2n -+ z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n)`` with ``z`` the
    normal ``(1 + confidence)/2`` quantile (Wilson 1927). Unlike the Wald
    interval it stays inside [0, 1] and is not degenerate at 0 or n successes.
    """
    _check_confidence(confidence)
    if n < 1:
        raise ValueError(f"n must be an integer >= 1, got {n}")
    if not 0 <= successes <= n:
        raise ValueError(f"successes must be in [0, n={n}], got {successes}")
    z = NormalDist().inv_cdf(0.5 + confidence / 2)
    p = successes / n
    denominator = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denominator
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denominator
    return max(0.0, centre - half), min(1.0, centre + half)


def _t_cdf_above_zero(x: float, df: float) -> float:
    """P(0 < T < x) for Student's t with ``df`` degrees of freedom, x >= 0 (Simpson's rule)."""
    log_norm = math.lgamma((df + 1) / 2) - math.lgamma(df / 2) - 0.5 * math.log(df * math.pi)
    # In u = arctan(t / sqrt(df)) the integrand is smooth and bounded on [0, pi/2), even
    # for df = 1, where a grid in t would need thousands of points to reach the tail.
    u_max = math.atan(x / math.sqrt(df))
    u = np.linspace(0.0, u_max, 1025)
    t = np.sqrt(df) * np.tan(u)
    density = np.exp(log_norm - (df + 1) / 2 * np.log1p(t * t / df))
    integrand = density * np.sqrt(df) / np.cos(u) ** 2
    h = u_max / 1024
    simpson = (
        integrand[0] + integrand[-1] + 4 * integrand[1:-1:2].sum() + 2 * integrand[2:-1:2].sum()
    )
    return float(h / 3 * simpson)


def t_quantile(probability: float, df: float) -> float:
    """Quantile of Student's t distribution, for ``probability`` in (0.5, 1), by bisection."""
    if not 0.5 < probability < 1.0:
        raise ValueError(f"probability must be in (0.5, 1), got {probability}")
    if df <= 0:
        raise ValueError(f"df must be > 0, got {df}")
    target = probability - 0.5
    low, high = 0.0, 1.0
    while _t_cdf_above_zero(high, df) < target:
        high *= 2.0
    for _ in range(60):
        mid = 0.5 * (low + high)
        if _t_cdf_above_zero(mid, df) < target:
            low = mid
        else:
            high = mid
    return 0.5 * (low + high)


def t_two_sided_p(t: float, df: float) -> float:
    """Two-sided p-value ``P(|T| >= |t|)`` of Student's t with ``df`` degrees of freedom."""
    if df <= 0:
        raise ValueError(f"df must be > 0, got {df}")
    if not math.isfinite(t):
        return 0.0 if math.isinf(t) else math.nan
    return float(min(1.0, max(0.0, 1.0 - 2.0 * _t_cdf_above_zero(abs(t), df))))


def mean_interval(
    values: Sequence[float] | np.ndarray, confidence: float = 0.95
) -> tuple[float, float, float]:
    """``(mean, low, high)``: Student-t interval ``mean -+ t_{(1+c)/2, n-1} s / sqrt(n)``.

    With one value there is no spread to estimate and the bounds are NaN
    (``write_json`` stores them as null).
    """
    _check_confidence(confidence)
    array = np.asarray(values, dtype=np.float64)
    if array.ndim != 1 or array.size == 0:
        raise ValueError(f"values must be a non-empty 1-D sequence, got shape {array.shape}")
    mean = float(array.mean())
    if array.size == 1:
        return mean, math.nan, math.nan
    half = t_quantile(0.5 + confidence / 2, array.size - 1) * float(
        array.std(ddof=1) / math.sqrt(array.size)
    )
    return mean, mean - half, mean + half


# --- episodes ----------------------------------------------------------------


@dataclass(frozen=True)
class EpisodeStats:
    """What one evaluation episode measured (ground truth from the env's ``info``)."""

    seed: int
    steps: int
    crashed: bool
    cost_rate: float
    """Fraction of steps with a positive ``info["cost"]``."""
    mean_speed_mps: float
    episode_return: float
    min_ttc_s: float
    """Capped at ``TTC_CAP_S``."""
    progress_m: float
    weather: str | None = None
    """The preset at reset (the episode's draw under ``"mix"``); None in reports
    written before it was recorded."""
    severity: float | None = None
    """The degradation's severity at reset."""


def to_env_action(action: Any, discrete: bool) -> Any:
    """A policy's output -> what ``env.step`` takes: an int, or a float32 vector."""
    array = np.asarray(action)
    if discrete:
        return int(array.reshape(-1)[0])
    return array.astype(np.float32).reshape(-1)


def policy_observation(policy: Any, observation: Any) -> Any:
    """``observation`` cut to the keys of the policy's Dict observation space.

    The env's observation may hold keys a policy was not trained on (the
    shipped policy predates ``"clear_range"`` and ``"sensor_condition"``); SB3
    refuses a dict with a key its space lacks, so those keys are dropped. The
    space is the policy's ``observation_space`` or its ``model``'s (a
    :class:`agents.policies.sampled.SampledPolicy`); a policy without one (the
    rule, the constants) or a non-Dict space gets ``observation`` unchanged.
    Raises ``PolicyError`` naming the keys when the policy needs one the
    observation lacks.
    """
    from gymnasium import spaces

    space = getattr(policy, "observation_space", None)
    if space is None:
        space = getattr(getattr(policy, "model", None), "observation_space", None)
    if not isinstance(space, spaces.Dict) or not isinstance(observation, dict):
        return observation
    if set(observation) == set(space.spaces):
        return observation
    missing = [key for key in space.spaces if key not in observation]
    if missing:
        raise PolicyError(
            f"the policy needs the observation keys {missing}, which the environment "
            f"does not give (it gives {sorted(observation)})"
        )
    return {key: observation[key] for key in space.spaces}


StepObserver = Callable[[dict[str, Any], dict[str, Any], Any], None]
"""Called as ``(observation, info, env_action)`` before each step: what the policy
saw (with the ``info`` of the same frame) and the action it chose."""
StepResult = Callable[[dict[str, Any], float, dict[str, Any]], None]
"""Called as ``(observation, reward, info)`` after each step: what the step returned."""


def run_episode(
    env: Any,
    policy: Policy,
    seed: int,
    observer: StepObserver | None = None,
    on_step: StepResult | None = None,
    max_steps: int | None = None,
) -> EpisodeStats:
    """Run one episode of ``env`` (a Gymnasium env) with ``policy``, reset with ``seed``.

    The policy acts deterministically, except a :class:`SampledPolicy`: its
    draws are reseeded from ``seed``, so the episode replays exactly.
    ``observer``, if given, sees every decision (``StepObserver``), ``on_step``
    every step's result (``StepResult``); ``max_steps`` ends the episode
    early (None: at termination or truncation). The one episode loop of the
    package: evaluation, crash replays and ``mcff demo`` all drive through it.
    """
    from gymnasium import spaces

    from agents.policies.sampled import SampledPolicy

    deterministic = True
    if isinstance(policy, SampledPolicy):
        policy.reseed(seed)
        deterministic = False

    discrete = isinstance(env.action_space, spaces.Discrete)
    observation, first = env.reset(seed=seed)
    info = first
    state = None
    episode_start = np.ones((1,), dtype=bool)
    steps = 0
    costs = 0
    crashed = False
    speeds: list[float] = []
    total = 0.0
    min_ttc = TTC_CAP_S
    progress = 0.0
    done = False
    while not done and (max_steps is None or steps < max_steps):
        action, state = policy.predict(
            policy_observation(policy, observation),
            state=state,
            episode_start=episode_start,
            deterministic=deterministic,
        )
        episode_start = np.zeros((1,), dtype=bool)
        env_action = to_env_action(action, discrete)
        if observer is not None:
            observer(observation, info, env_action)
        observation, reward, terminated, truncated, info = env.step(env_action)
        steps += 1
        total += float(reward)
        costs += int(float(info.get("cost", 0.0)) > 0.0)
        crashed = crashed or bool(info.get("crashed", False))
        speeds.append(float(info["speed_mps"]))
        ttc = float(info.get("ttc_s", math.inf))
        min_ttc = min(min_ttc, ttc if math.isfinite(ttc) else TTC_CAP_S)
        progress = float(info.get("progress_m", progress))
        done = bool(terminated or truncated)
        if on_step is not None:
            on_step(observation, float(reward), info)
    return EpisodeStats(
        seed=seed,
        steps=steps,
        crashed=crashed,
        cost_rate=costs / steps,
        mean_speed_mps=float(np.mean(speeds)),
        episode_return=total,
        min_ttc_s=max(0.0, min_ttc),
        progress_m=progress,
        weather=first.get("weather"),
        severity=None if first.get("severity") is None else float(first["severity"]),
    )


def episode_seeds(seed: int, episodes: int) -> list[int]:
    """The reset seeds of ``episodes`` evaluation episodes, the same for every preset and policy."""
    if episodes < 1:
        raise ConfigError(f"episodes must be an integer >= 1, got {episodes}")
    return [int(s) for s in np.random.default_rng(seed).integers(0, 2**31 - 1, size=episodes)]


# --- summaries ---------------------------------------------------------------


@dataclass(frozen=True)
class Estimate:
    """A point estimate with its confidence interval; ``method`` is "wilson" or "t"."""

    value: float
    low: float | None
    high: float | None
    method: str


def _finite_or_none(x: float) -> float | None:
    return x if math.isfinite(x) else None


def summarize(episodes: Sequence[EpisodeStats], confidence: float = 0.95) -> dict[str, Estimate]:
    """Every metric of ``METRICS`` over ``episodes`` with its interval."""
    n = len(episodes)
    if n == 0:
        raise ValueError("episodes must not be empty")
    crashes = sum(e.crashed for e in episodes)
    low, high = wilson_interval(crashes, n, confidence)
    out = {"collision_rate": Estimate(crashes / n, low, high, "wilson")}
    per_episode = {
        "cost_rate": [e.cost_rate for e in episodes],
        "mean_speed_mps": [e.mean_speed_mps for e in episodes],
        "return": [e.episode_return for e in episodes],
        "min_ttc_s": [e.min_ttc_s for e in episodes],
        "progress_m": [e.progress_m for e in episodes],
    }
    for name, values in per_episode.items():
        mean, lo, hi = mean_interval(values, confidence)
        floor, ceiling = SUPPORT.get(name, (-math.inf, math.inf))
        lo, hi = (float(np.clip(b, floor, ceiling)) for b in (lo, hi))  # NaN stays NaN
        out[name] = Estimate(mean, _finite_or_none(lo), _finite_or_none(hi), "t")
    return out


@dataclass(frozen=True)
class EvalConfig:
    """What ``evaluate`` runs."""

    presets: tuple[str, ...] = ("clear",)
    """Weather presets (``mcff_gym.sensing.degradation.PRESET_NAMES``), each evaluated
    separately."""
    episodes: int = 50
    """Episodes per preset, >= 1."""
    seed: int = 0
    """Root seed of the episode seeds, >= 0."""
    perception: str = "mcff"
    """``"mcff"``, ``"blind"`` or ``"oracle"``."""
    confidence: float = 0.95
    """Level of every interval, in (0, 1)."""
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    """Further ``gym.make`` keyword arguments (e.g. ``vehicles_count``, ``action_type``)."""
    stochastic: bool = False
    """Draw actions from the policy's distribution (PPO only) instead of taking its mode."""

    def __post_init__(self) -> None:
        from mcff_gym.sensing.degradation import PRESET_NAMES

        if not self.presets:
            raise ConfigError("presets must name at least one weather preset")
        for preset in self.presets:
            if preset not in PRESET_NAMES:
                raise ConfigError(f"presets: {preset!r} is not one of {PRESET_NAMES}")
        if self.episodes < 1:
            raise ConfigError(f"episodes must be an integer >= 1, got {self.episodes}")
        if self.seed < 0:
            raise ConfigError(f"seed must be an integer >= 0, got {self.seed}")
        if self.perception not in PERCEPTION_MODES:
            raise ConfigError(
                f"perception must be one of {PERCEPTION_MODES}, got {self.perception!r}"
            )
        _check_confidence(self.confidence)
        for key in ("weather", "perception"):
            if key in self.env_kwargs:
                raise ConfigError(f"env_kwargs must not set {key!r}: it has its own field")


def evaluate(
    policy: Policy,
    config: EvalConfig,
    label: str = "policy",
    progress: Callable[[str, int, int], None] | None = None,
    on_episode: Callable[[str, int, EpisodeStats], None] | None = None,
) -> dict[str, Any]:
    """Evaluate ``policy`` on every preset of ``config``; returns the JSON-ready report.

    ``progress(preset, done, total)`` is called after each episode, if given,
    and ``on_episode(preset, index, stats)`` with the finished episode (e.g. an
    :class:`EpisodeJournal`, so that a crash keeps what was done). Raises
    :class:`PolicyError` before the first episode when the policy does not fit
    the env's observation space.
    Layout: ``{"policy", "perception", "seed", "episodes", "confidence", "actions", "intervals",
    "env_kwargs", "presets": {preset: {"metrics": {name: Estimate}, "episodes": [...]}}}``.
    """
    import gymnasium as gym

    from agents.policies.sampled import sampled

    if config.stochastic:
        # Refuses a policy without an actor-critic distribution before any episode runs.
        policy = sampled(policy)
    seeds = episode_seeds(config.seed, config.episodes)
    presets: dict[str, Any] = {}
    for preset in config.presets:
        env = gym.make(ENV_ID, perception=config.perception, weather=preset, **config.env_kwargs)
        try:
            check_policy_fits(policy, env, label)
            stats = []
            for index, seed in enumerate(seeds):
                stats.append(run_episode(env, policy, seed))
                if on_episode is not None:
                    on_episode(preset, index, stats[-1])
                if progress is not None:
                    progress(preset, index + 1, len(seeds))
        finally:
            env.close()
        presets[preset] = {
            "metrics": {k: asdict(v) for k, v in summarize(stats, config.confidence).items()},
            "episodes": [asdict(s) for s in stats],
        }
    return {
        "policy": label,
        "perception": config.perception,
        "seed": config.seed,
        "episodes": config.episodes,
        "confidence": config.confidence,
        "actions": "sampled" if config.stochastic else "deterministic",
        "intervals": {"collision_rate": "wilson", "other metrics": "student t over episodes"},
        "env_kwargs": config.env_kwargs,
        "presets": presets,
    }


# --- policies by name --------------------------------------------------------


@dataclass(frozen=True)
class LoadedPolicy:
    """A policy with what evaluation needs to know about it."""

    policy: Policy
    label: str
    perception: str | None
    """The perception it was trained with, when known (from the run's manifest)."""
    continuous: bool
    """Whether it emits continuous actions (the env then needs ``action_type="continuous"``)."""


def _find_manifest(path: Path) -> dict[str, Any] | None:
    for folder in (path.parent, path.parent.parent, path.parent.parent.parent):
        candidate = folder / "manifest.json"
        if candidate.is_file():
            return dict(json.loads(candidate.read_text()))
    return None


def shipped_manifest(path: Path) -> dict[str, Any]:
    """The manifest ``<stem>.json`` beside a shipped policy's zip: how it was made (algo,
    perception, hidden keys, weather mix, detector checkpoint hash, command) and the
    regression episodes recorded when it was shipped. PolicyError when missing or bad."""
    manifest_path = path.with_suffix(".json")
    try:
        manifest = json.loads(manifest_path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise PolicyError(f"shipped policy manifest {manifest_path}: {_first_line(exc)}") from None
    if not isinstance(manifest, dict) or "perception" not in manifest or "algo" not in manifest:
        raise PolicyError(f"shipped policy manifest {manifest_path} lacks algo or perception")
    return manifest


def load_policy(
    spec: str, algo: str = "auto", rule: CautiousRuleConfig | None = None
) -> LoadedPolicy:
    """A policy from a name in ``BUILTIN_POLICIES`` or a path to an SB3 ``.zip``.

    ``rule`` configures ``cautious-rule`` (default: ``CautiousRuleConfig()``) and is
    refused, with a PolicyError, for any other policy.

    ``algo`` ("auto", "ppo", "dqn", "sac") picks the SB3 class; "auto" reads the
    ``manifest.json`` that ``mcff agent train`` writes beside the run (in the
    zip's folder or up to two above) and falls back on PPO. Raises
    ``FileNotFoundError`` naming the file when the zip (or the shipped default)
    is missing, :class:`PolicyError` (a ``ValueError``) naming it when it is not an
    SB3 model. Whether it fits an env is :func:`check_policy_fits`'s question.
    """
    from agents.policies.constant import ConstantPolicy
    from agents.policies.rule import CautiousRulePolicy

    if rule is not None and spec != "cautious-rule":
        raise PolicyError(f"a rule configuration applies to cautious-rule only, not {spec!r}")
    if spec == "cautious-rule":
        return LoadedPolicy(CautiousRulePolicy(rule), spec, None, False)
    if spec in ("idle", "slower"):
        return LoadedPolicy(ConstantPolicy(spec.upper()), spec, None, False)
    if spec in SHIPPED_POLICIES:
        path = SHIPPED_POLICIES[spec]
        if not path.is_file():
            raise FileNotFoundError(
                f"the shipped policy {spec!r} ({path}) is not there; train it with "
                "`mcff agent train` and ship it with `python studies/ship_policy.py` "
                '(docs/agents.md, "The shipped policies")'
            )
        manifest: dict[str, Any] | None = shipped_manifest(path)
    else:
        path = Path(spec)
        if not path.is_file():
            raise FileNotFoundError(
                f"policy {spec!r} is neither one of {BUILTIN_POLICIES} nor an existing file"
            )
        manifest = _find_manifest(path)
    from agents.train import ALGORITHMS

    if algo == "auto":
        algo = str(manifest.get("algo", "ppo")) if manifest else "ppo"
    if algo not in ALGORITHMS:
        raise PolicyError(f"algo must be 'auto' or one of {tuple(ALGORITHMS)}, got {algo!r}")
    from gymnasium import spaces

    try:
        model = ALGORITHMS[algo].load(str(path), device="cpu")
    except (zipfile.BadZipFile, KeyError, ValueError, RuntimeError, TypeError) as exc:
        # TypeError: another algorithm's zip (its policy kwargs do not fit this class).
        raise PolicyError(
            f"policy file {path} is not a readable SB3 {algo} model "
            f"(another algorithm's? pass its algo): {_first_line(exc)}"
        ) from exc
    except Exception as exc:  # SB3 asserts on zips it cannot make sense of
        raise PolicyError(
            f"policy file {path} is not an SB3 {algo} model: {_first_line(exc)}"
        ) from exc
    return LoadedPolicy(
        policy=model,
        label=spec if spec in SHIPPED_POLICIES else str(path),
        perception=str(manifest["perception"]) if manifest and "perception" in manifest else None,
        continuous=isinstance(model.action_space, spaces.Box),
    )


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _space_fits(policy_space: Any, env_space: Any) -> bool:
    """Whether the env's observations, trimmed by :func:`policy_observation`, fit the policy.

    A Dict policy space fits when every key it has is in the env's space with
    the same subspace; keys the env adds later (e.g. ``clear_range``) are dropped.
    """
    from gymnasium import spaces

    if isinstance(policy_space, spaces.Dict) and isinstance(env_space, spaces.Dict):
        return all(
            key in env_space.spaces and env_space.spaces[key] == sub
            for key, sub in policy_space.spaces.items()
        )
    return bool(policy_space == env_space)


def check_policy_fits(policy: Any, env: Any, label: str) -> None:
    """PolicyError naming ``label`` when ``policy`` was trained on another observation space.

    The env may hold keys the policy's Dict space lacks (they are dropped
    before ``predict``); a missing key or a differently shaped one does not fit.

    SB3 would otherwise fail inside ``predict`` with a bare AssertionError (or
    silently feed a differently shaped observation). Policies without an
    ``observation_space`` (the rule, the constants) fit every env.
    """
    model = getattr(policy, "model", policy)  # a SampledPolicy wraps its SB3 model
    space = getattr(model, "observation_space", None)
    if space is None:
        return
    if not _space_fits(space, env.observation_space):
        raise PolicyError(
            f"policy {label} was trained on another observation space than this env's "
            f"(policy {_space_summary(space)}; env {_space_summary(env.observation_space)}): "
            "train it with these env arguments, or evaluate it with the ones it was trained with"
        )


def _space_summary(space: Any) -> str:
    from gymnasium import spaces

    if isinstance(space, spaces.Dict):
        return "{" + ", ".join(f"{k}: {v.shape}" for k, v in space.spaces.items()) + "}"
    return str(getattr(space, "shape", space))


def _clean(value: Any) -> Any:
    """``value`` with NaN and inf (at any depth) as None, tuples as lists: JSON-ready."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    return value


def journal_path(path: Path) -> Path:
    """Where the per-episode journal of the report ``path`` goes: ``OUT.jsonl`` beside it."""
    return path.with_name(path.name + "l") if path.suffix == ".json" else Path(f"{path}.jsonl")


class EpisodeJournal:
    """Appends each finished episode to a JSONL file, one line per episode, flushed at once.

    A crash or a Ctrl-C in a long evaluation keeps every episode that
    finished; each line is ``{"preset": ..., "index": ..., **EpisodeStats}``.
    Opening truncates an older journal of the same report.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "w")

    def __call__(self, preset: str, index: int, stats: EpisodeStats) -> None:
        record = {"preset": preset, "index": index, **asdict(stats)}
        self._file.write(json.dumps(_clean(record), sort_keys=True, allow_nan=False) + "\n")
        self._file.flush()
        os.fsync(self._file.fileno())

    def close(self) -> None:
        self._file.close()


def write_json(report: dict[str, Any], path: Path) -> None:
    """Write ``report`` as JSON (NaN-free: NaN and inf become null), atomically."""
    text = json.dumps(_clean(report), indent=1, sort_keys=True, allow_nan=False) + "\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    # Through a unique temporary file beside it, then a rename: an interrupted
    # write never leaves half a report, and two writers never share the temp file.
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as handle:
            handle.write(text)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
