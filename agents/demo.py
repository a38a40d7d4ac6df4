"""``mcff demo``: one MCFFDrive-v0 episode as an MP4 and a JSON summary.

The env runs with ``render_mode="rgb_array"`` inside Gymnasium's
``RecordVideo`` wrapper (moviepy writes the MP4), so each video frame is the
env's own ``render()``: the camera image with ground-truth (black), predicted
(green) and uncertainty (purple) boxes beside the bird's-eye panel
(:mod:`mcff_gym.rendering`). The policy is passed in (``mcff demo`` loads
the shipped PPO agent, or the policy named by ``--policy``), so this module
does not import ``agents``.

Summary fields (``summary.json``):

- ``return``: sum of rewards; ``steps``: env steps taken;
- ``collision``: whether the ego crashed; ``cost``: sum of ``info["cost"]``;
- ``mean_speed_mps``: mean of ``info["speed_mps"]`` over the steps;
- ``distance_m``: the last ``info["progress_m"]`` (distance this episode);
- ``mean_mau_m`` / ``mean_nmi``: means over the steps with detections of the
  observation's scene summaries (per-step mean MAU in metres, mean clipped
  NMI); None when nothing was detected (or under ``perception="blind"``,
  which hides them from the policy and so reports zeros);
- ``weather`` / ``severity``: from the first step's ``info``; ``video``: the MP4;
- ``policy``: the label of the policy that drove.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from detector.errors import ConfigError, MissingCheckpointError
from mcff_gym import PERCEPTION_MODES as PERCEPTIONS
from mcff_gym.sensing.degradation import PRESET_NAMES

VIDEO_PREFIX = "mcff-demo"
SUMMARY_NAME = "summary.json"


if TYPE_CHECKING:
    from agents.evaluate import Policy


@dataclass(frozen=True)
class DemoConfig:
    """One demo episode."""

    seed: int = 0
    """Seed of the episode's reset, >= 0."""
    weather: str = "mix"
    """A ``mcff_gym.sensing.degradation.PRESET_NAMES`` preset, or ``"mix"``."""
    steps: int | None = None
    """Most steps to drive, >= 1; None: the whole episode (``duration_s``)."""
    perception: str = "mcff"
    """``"mcff"``, ``"oracle"`` (ground truth; no checkpoint needed) or ``"blind"``."""
    detector_checkpoint: str = "default"
    """Detector checkpoint path, or ``"default"`` for the shipped one."""
    fps: int | None = None
    """Video frame rate, >= 1; None: the env's ``metadata["render_fps"]``."""
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    """Further ``gym.make("MCFFDrive-v0", **env_kwargs)`` options (e.g. ``vehicles_count``)."""

    def __post_init__(self) -> None:
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError(f"DemoConfig.seed must be an integer >= 0, got {self.seed!r}")
        for name in ("steps", "fps"):
            value = getattr(self, name)
            if value is not None and (
                isinstance(value, bool) or not isinstance(value, int) or value < 1
            ):
                raise ConfigError(
                    f"DemoConfig.{name} must be None or an integer >= 1, got {value!r}"
                )
        if self.weather not in PRESET_NAMES:
            raise ConfigError(
                f"DemoConfig.weather must be one of {list(PRESET_NAMES)}, got {self.weather!r}"
            )
        if self.perception not in PERCEPTIONS:
            raise ConfigError(
                f"DemoConfig.perception must be one of {list(PERCEPTIONS)}, got {self.perception!r}"
            )
        reserved = {"weather", "perception", "detector_checkpoint", "render_mode"}
        clash = sorted(reserved & set(self.env_kwargs))
        if clash:
            raise ConfigError(f"DemoConfig.env_kwargs must not set {clash}: use the fields")


@dataclass(frozen=True)
class DemoSummary:
    """What one demo episode did (``summary.json``; see the module docstring)."""

    episode_return: float
    steps: int
    collision: bool
    mean_speed_mps: float
    distance_m: float
    mean_mau_m: float | None
    mean_nmi: float | None
    cost: float
    weather: str
    severity: float | None
    perception: str
    seed: int
    detector_checkpoint: str | None
    video: str | None
    policy: str

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["return"] = out.pop("episode_return")
        return out


def check_checkpoint(path: str) -> Path:
    """The resolved checkpoint file, once it loads.

    Raises :class:`MissingCheckpointError` saying how to make it when it is
    missing, and :class:`~detector.errors.CheckpointError` naming it when it is
    corrupt, of another version or holds non-finite weights, before any work.
    """
    from detector.io.checkpoint import load_checkpoint, resolve_checkpoint

    resolved = resolve_checkpoint(path)
    if resolved.is_file():
        load_checkpoint(resolved)
        return resolved
    if path == "default":
        how = (
            "the package ships no trained detector yet; train and calibrate one with\n"
            "  mcff sandbox generate --out data/sandbox --frames 2000 --seed 0 --weather mix\n"
            f"  mcff detector train --data data/sandbox --out {resolved}\n"
            f"  mcff detector calibrate --data data/sandbox --checkpoint {resolved}\n"
            "or pass --detector-checkpoint PATH, or --perception oracle (ground-truth boxes)"
        )
    else:
        how = "pass an existing file to --detector-checkpoint (or use 'default')"
    raise MissingCheckpointError(f"detector checkpoint {resolved} does not exist: {how}")


def run_demo(
    out_dir: str | Path,
    config: DemoConfig,
    policy: Policy,
    progress: bool = True,
    policy_label: str = "policy",
) -> DemoSummary:
    """Drive one episode with ``policy``, record it, and write ``out_dir/summary.json``.

    ``policy_label`` names the policy in the summary. Raises
    :class:`MissingCheckpointError` before any work when the detector
    checkpoint is needed and missing.
    """
    import gymnasium as gym
    from gymnasium.wrappers import RecordVideo

    import mcff_gym  # noqa: F401  (registers MCFFDrive-v0)
    from agents.evaluate import check_policy_fits, run_episode
    from mcff_gym.observation import MAX_HALF_WIDTH_M

    checkpoint = None
    if config.perception != "oracle":
        checkpoint = str(check_checkpoint(config.detector_checkpoint))
    out = Path(out_dir)
    kwargs: dict[str, Any] = {
        "weather": config.weather,
        "perception": config.perception,
        **config.env_kwargs,
    }
    if checkpoint is not None:
        kwargs["detector_checkpoint"] = checkpoint
    env = gym.make("MCFFDrive-v0", render_mode="rgb_array", **kwargs)
    try:
        check_policy_fits(policy, env, policy_label)
    except BaseException:
        env.close()
        raise
    limit = int(env.get_wrapper_attr("config").max_episode_steps)
    total = min(config.steps or limit, limit)
    env = RecordVideo(
        env,
        video_folder=str(out),
        episode_trigger=lambda episode: episode == 0,
        name_prefix=VIDEO_PREFIX,
        fps=config.fps,
        disable_logger=True,
    )

    # --- drive (the agents' episode loop) ---------------------------------------------
    costs: list[float] = []
    maus: list[float] = []
    nmis: list[float] = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, desc="mcff demo", unit="step")

    def record(obs: dict[str, Any], reward: float, info: dict[str, Any]) -> None:
        costs.append(float(info.get("cost", 0.0)))
        scene = np.asarray(obs["scene"], dtype=np.float64)
        if scene[2] > 0:
            maus.append(float(scene[0]) * MAX_HALF_WIDTH_M)
            nmis.append(float(scene[1]))
        if bar is not None:
            bar.update(1)

    try:
        stats = run_episode(env, policy, config.seed, on_step=record, max_steps=config.steps)
    finally:
        if bar is not None:
            bar.close()
        # Closing the wrapper finishes the MP4 when the episode was cut short.
        env.close()

    # --- summarise ----------------------------------------------------------------------
    out.mkdir(parents=True, exist_ok=True)
    videos = sorted(out.glob(f"{VIDEO_PREFIX}-episode-0*.mp4"))
    summary = DemoSummary(
        episode_return=stats.episode_return,
        steps=stats.steps,
        collision=stats.crashed,
        mean_speed_mps=stats.mean_speed_mps,
        distance_m=stats.progress_m,
        mean_mau_m=float(np.mean(maus)) if maus else None,
        mean_nmi=float(np.mean(nmis)) if nmis else None,
        cost=float(np.sum(costs)),
        weather=str(stats.weather) if stats.weather is not None else config.weather,
        severity=stats.severity,
        perception=config.perception,
        seed=config.seed,
        detector_checkpoint=checkpoint,
        video=str(videos[0]) if videos else None,
        policy=policy_label,
    )
    (out / SUMMARY_NAME).write_text(json.dumps(summary.to_dict(), indent=1, sort_keys=True) + "\n")
    return summary
