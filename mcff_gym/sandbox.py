"""The sandbox: a KITTI-layout synthetic dataset with ground truth.

``generate(out_dir, config)`` runs episodes of traffic, mirrors each saved
step into the pybullet scene, renders the camera and the LiDAR, computes the
ground truth (before degradation), degrades the sensors (weather preset and
severity drawn per episode) and writes, per frame (docs/sandbox.md)::

    OUT/training/image_2/NNNNNN.png      degraded RGB
    OUT/training/velodyne/NNNNNN.bin     degraded points, float32 x y z intensity
    OUT/training/calib/NNNNNN.txt        P0-P3, R0_rect, Tr_velo_to_cam, Tr_imu_to_velo
    OUT/training/label_2/NNNNNN.txt      ground truth, 15 fields (empty file: no object)
    OUT/meta/NNNNNN.json                 weather, severity, seed, image scale, lidar_hits
    OUT/ImageSets/{train,calib,test}.txt split by episode

Randomness: ``np.random.SeedSequence(seed)`` spawns one child per episode,
and each child spawns the traffic's, the policy's, the severity's and the
degradation's generators, so the same seed writes the same bytes in every
file. The whole dataset is written into a hidden ``.OUT.partial-*`` folder
beside ``out_dir`` and moved into place at the end, so an interrupted run
never leaves a half-written dataset, nor one mixed with an older one; the
partial folder is removed on failure, Ctrl-C and SIGTERM. A run holds an
exclusive lock (``.OUT.lock`` beside ``out_dir``) from its checks to the move,
so two runs aimed at one folder cannot replace each other: the second is
refused; and the move never replaces a folder that someone else filled after
the start. ``generate(..., workers=N)`` writes whole episodes in N processes
(the caller and N - 1 spawned ones) and renames them into global frame order:
the same bytes as one worker (see "workers" below).
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import multiprocessing
import os
import shutil
import signal
import sys
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Generator, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from gymnasium import spaces
from tqdm import tqdm

from detector.errors import ConfigError, DataError
from detector.frames import KITTI_IMAGE_HEIGHT_PX, Frame
from detector.io.kitti import SPLITS, format_frame_id, frame_paths, write_frame, write_split
from mcff_gym.sensing.camera import CameraConfig, CameraImage
from mcff_gym.sensing.degradation import (
    PRESET_NAMES,
    UNIFORM_MIX,
    Degradation,
    DegradationConfig,
    checked_mix_weights,
)
from mcff_gym.sensing.lidar import LidarConfig, LidarScan
from mcff_gym.sensing.rig import RigConfig
from mcff_gym.sensing.sensors import SensorSuite
from mcff_gym.world.ground_truth import GroundTruth
from mcff_gym.world.scene import SceneConfig
from mcff_gym.world.traffic import Traffic, TrafficConfig, TrafficState

POLICIES = ("lane_keep", "random")


@dataclass(frozen=True)
class SandboxConfig:
    """What ``generate`` writes.

    - ``frames``: frames in the dataset, >= 1.
    - ``seed``: root seed, >= 0; the same seed gives the same bytes.
    - ``weather``: one of ``WEATHER_PRESETS`` or ``"mix"`` (one preset drawn
      per episode by the degradation's generator).
    - ``weather_mix_weights``: the odds of each of ``WEATHER_PRESETS`` under
      ``"mix"`` (finite, >= 0, not all 0; uniform by default, and only the
      default with any other weather), as the env's option of that name.
    - ``severity_range``: ``(lo, hi)`` within [0, 1]; each episode's severity
      is drawn uniformly from it and held for the episode.
    - ``frames_per_episode``: saved frames per episode, >= 1 (an episode also
      ends early when the ego crashes or the traffic's duration runs out).
    - ``steps_between_frames``: policy steps between saved frames, >= 1;
      the first frame of an episode is its reset state.
    - ``policy``: the ego's actions, ``"lane_keep"`` (mostly IDLE, some
      FASTER/SLOWER; zero steering for continuous actions) or ``"random"``
      (uniform over the action space), drawn from the episode's generator.
    - ``split_fractions``: ``(train, calib, test)`` fractions of the episodes,
      each >= 0, summing to 1; whole episodes go to one split.
    - ``traffic``, ``scene``, ``camera``, ``lidar``, ``rig``: the simulation's
      configs.
    """

    frames: int = 100
    seed: int = 0
    weather: str = "clear"
    weather_mix_weights: tuple[float, ...] = UNIFORM_MIX
    severity_range: tuple[float, float] = (0.0, 1.0)
    frames_per_episode: int = 10
    steps_between_frames: int = 2
    policy: str = "lane_keep"
    split_fractions: tuple[float, float, float] = (0.7, 0.15, 0.15)
    traffic: TrafficConfig = field(default_factory=TrafficConfig)
    scene: SceneConfig = field(default_factory=SceneConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    lidar: LidarConfig = field(default_factory=LidarConfig.dense)
    rig: RigConfig = field(default_factory=RigConfig)

    def __post_init__(self) -> None:
        for name in ("frames", "frames_per_episode", "steps_between_frames"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ConfigError(f"SandboxConfig.{name} must be an integer >= 1, got {value!r}")
        if (
            isinstance(self.seed, bool)
            or not isinstance(self.seed, (int, np.integer))
            or self.seed < 0
        ):
            raise ConfigError(f"SandboxConfig.seed must be an integer >= 0, got {self.seed!r}")
        if self.weather not in PRESET_NAMES:
            raise ConfigError(
                f"SandboxConfig.weather must be one of {list(PRESET_NAMES)}, got {self.weather!r}"
            )
        object.__setattr__(
            self,
            "weather_mix_weights",
            checked_mix_weights(self.weather_mix_weights, self.weather, "SandboxConfig"),
        )
        if self.policy not in POLICIES:
            raise ConfigError(
                f"SandboxConfig.policy must be one of {list(POLICIES)}, got {self.policy!r}"
            )
        lo_hi = tuple(float(v) for v in self.severity_range)
        if len(lo_hi) != 2 or not 0.0 <= lo_hi[0] <= lo_hi[1] <= 1.0:
            raise ConfigError(
                "SandboxConfig.severity_range must be (lo, hi) with 0 <= lo <= hi <= 1, "
                f"got {self.severity_range!r}"
            )
        object.__setattr__(self, "severity_range", lo_hi)
        fractions = tuple(float(v) for v in self.split_fractions)
        if (
            len(fractions) != len(SPLITS)
            or min(fractions) < 0
            or not np.isclose(sum(fractions), 1.0)
        ):
            raise ConfigError(
                "SandboxConfig.split_fractions must be 3 fractions (train, calib, test), "
                f"each >= 0, summing to 1, got {self.split_fractions!r}"
            )
        object.__setattr__(self, "split_fractions", fractions)
        kinds = {
            "traffic": TrafficConfig,
            "scene": SceneConfig,
            "camera": CameraConfig,
            "lidar": LidarConfig,
            "rig": RigConfig,
        }
        for name, kind in kinds.items():
            if not isinstance(getattr(self, name), kind):
                raise ConfigError(
                    f"SandboxConfig.{name} must be a {kind.__name__}, "
                    f"got {type(getattr(self, name)).__name__}"
                )

        if self.scene.lanes_count != self.traffic.lanes_count:
            raise ConfigError(
                f"SandboxConfig.scene.lanes_count ({self.scene.lanes_count}) must equal "
                f"traffic.lanes_count ({self.traffic.lanes_count})"
            )

    @property
    def image_scale(self) -> float:
        """Image height over KITTI's 375 px (scales the difficulty thresholds)."""
        return self.camera.height_px / KITTI_IMAGE_HEIGHT_PX


@dataclass(frozen=True)
class SandboxSummary:
    """What ``generate`` wrote: counts per split, difficulty and weather, and its speed."""

    out_dir: str
    frames: int
    episodes: int
    objects: int
    split_frames: dict[str, int]
    split_episodes: dict[str, int]
    difficulty_counts: dict[str, int]
    weather_frames: dict[str, int]
    elapsed_s: float
    replaced: bool = False
    """Whether it replaced a dataset that ``out_dir`` held before."""

    @property
    def frames_per_s(self) -> float:
        return self.frames / self.elapsed_s if self.elapsed_s > 0 else float("inf")

    def to_dict(self) -> dict[str, object]:
        return {
            "out_dir": self.out_dir,
            "frames": self.frames,
            "episodes": self.episodes,
            "objects": self.objects,
            "split_frames": dict(self.split_frames),
            "split_episodes": dict(self.split_episodes),
            "difficulty_counts": dict(self.difficulty_counts),
            "weather_frames": dict(self.weather_frames),
            "elapsed_s": self.elapsed_s,
            "frames_per_s": self.frames_per_s,
        }


# --- pure pieces ---------------------------------------------------------------------


def split_episodes(n_episodes: int, fractions: tuple[float, float, float]) -> np.ndarray:
    """(n_episodes,) split index (0 train, 1 calib, 2 test) per episode, in order.

    Counts by largest remainder of ``fractions * n``; a split with a positive
    fraction gets at least one episode whenever there are enough episodes,
    taken from the largest split, so that a small dataset still has a calib
    and a test split.
    """
    if n_episodes < 0:
        raise ConfigError(f"n_episodes must be >= 0, got {n_episodes}")
    f = np.asarray(fractions, dtype=np.float64)
    raw = f * n_episodes
    counts = np.floor(raw).astype(np.int64)
    order = np.argsort(-(raw - counts), kind="stable")
    counts[order[: n_episodes - int(counts.sum())]] += 1
    if n_episodes >= int((f > 0).sum()):
        for k in np.flatnonzero((f > 0) & (counts == 0)):
            counts[int(np.argmax(counts))] -= 1
            counts[k] += 1
    return np.repeat(np.arange(len(f)), counts)


def policy_action(
    action_space: spaces.Space,
    policy: str,
    rng: np.random.Generator,
    action_labels: dict[int, str] | None = None,
) -> int | np.ndarray:
    """One ego action drawn from ``rng`` (see ``SandboxConfig.policy``).

    ``action_labels`` names the discrete actions (``Traffic.action_labels``);
    ``"lane_keep"`` picks IDLE with probability 0.8, else FASTER or SLOWER
    (whichever of them exist), and falls back on uniform draws when the
    space has no IDLE action.
    """
    if policy not in POLICIES:
        raise ConfigError(f"policy must be one of {list(POLICIES)}, got {policy!r}")
    if isinstance(action_space, spaces.Discrete):
        n, start = int(action_space.n), int(action_space.start)
        index = {name: i for i, name in (action_labels or {}).items()}
        if policy == "random" or "IDLE" not in index:
            return start + int(rng.integers(n))
        # Mostly hold the lane and the speed; speed changes vary the gaps.
        others = [index[name] for name in ("FASTER", "SLOWER") if name in index]
        choices = [index["IDLE"], *others]
        p = [0.8, *([0.2 / len(others)] * len(others))] if others else [1.0]
        return start + int(rng.choice(choices, p=p))
    if isinstance(action_space, spaces.Box):
        low = np.where(np.isfinite(action_space.low), action_space.low, -1.0)
        high = np.where(np.isfinite(action_space.high), action_space.high, 1.0)
        if policy == "random":
            return rng.uniform(low, high).astype(action_space.dtype)
        # Continuous actions are (acceleration, steering): gentle throttle, wheel straight.
        action = np.zeros(action_space.shape, dtype=action_space.dtype)
        action.reshape(-1)[0] = 0.2 * rng.uniform(low.reshape(-1)[0], high.reshape(-1)[0])
        return action
    raise ConfigError(f"unsupported action space {action_space}")


# --- the frame pipeline --------------------------------------------------------------


@dataclass(frozen=True)
class CapturedFrame:
    """One saved step.

    ``frame`` what is written (degraded sensors, ground-truth labels and
    meta); ``truth`` the full ground truth; ``camera`` and ``scan`` the raw
    sensor outputs before degradation (with their id buffers); ``episode``
    the episode's index in the run.
    """

    frame: Frame
    truth: GroundTruth
    camera: CameraImage
    scan: LidarScan
    episode: int


def _captured(
    sensors: SensorSuite,
    frame_id: str,
    episode: int,
    state: TrafficState,
    degradation: Degradation,
    config: SandboxConfig,
) -> CapturedFrame:
    """Sync, render, label (before degradation), degrade: one frame of episode ``episode``."""
    capture = sensors.capture(frame_id, state, degradation, seed=config.seed)
    assert capture.camera is not None and capture.scan is not None  # captured with sensors
    return CapturedFrame(
        frame=capture.frame,
        truth=capture.truth,
        camera=capture.camera,
        scan=capture.scan,
        episode=episode,
    )


def episode_seeds(seed: int, episode: int) -> list[np.random.SeedSequence]:
    """The (traffic, policy, severity, degradation) seeds of episode ``episode``.

    Child ``episode`` of ``SeedSequence(seed)`` (what the ``episode + 1``-th
    ``spawn(1)`` gives), built directly so that any process can start at any
    episode without spawning the ones before it.
    """
    return np.random.SeedSequence(seed, spawn_key=(episode,)).spawn(4)


def _episode_frames(
    traffic: Traffic,
    sensors: SensorSuite,
    config: SandboxConfig,
    episode: int,
    first_frame: int,
    limit: int,
) -> Generator[CapturedFrame, None, None]:
    """Up to ``limit`` frames of episode ``episode``, with ids from ``first_frame`` on.

    Its first frame is the reset state, then one every ``steps_between_frames``
    policy steps until ``limit`` frames, a crash or the traffic's duration.
    What it yields depends on ``episode`` alone (not on the episodes that
    ``traffic`` and ``sensors`` ran before), and its first ``k`` frames do not
    depend on ``limit >= k``: what lets workers split a run by episodes.
    """
    traffic_seq, policy_seq, severity_seq, degradation_seq = episode_seeds(config.seed, episode)
    state = traffic.reset(np.random.default_rng(traffic_seq))
    policy_rng = np.random.default_rng(policy_seq)
    lo, hi = config.severity_range
    severity = float(np.random.default_rng(severity_seq).uniform(lo, hi))
    degradation = Degradation(
        DegradationConfig(
            preset=config.weather, severity=severity, mix_weights=config.weather_mix_weights
        )
    )
    degradation.reset(np.random.default_rng(degradation_seq))
    action_labels = traffic.action_labels
    for saved in range(limit):
        if saved > 0:
            for _ in range(config.steps_between_frames):
                action = policy_action(
                    traffic.action_space, config.policy, policy_rng, action_labels
                )
                state = traffic.step(action)
                if state.crashed:
                    break
            if state.crashed or state.time_s >= config.traffic.duration_s:
                return
        frame_id = format_frame_id(first_frame + saved)
        yield _captured(sensors, frame_id, episode, state, degradation, config)


def iter_frames(config: SandboxConfig) -> Generator[CapturedFrame, None, None]:
    """The ``config.frames`` frames of a run, in order, with ids ``000000``, ``000001``, ...

    Episode ``e`` draws everything from child ``e`` of ``SeedSequence(config.seed)``
    (``episode_seeds``); its first frame is the reset state, then one every
    ``steps_between_frames`` policy steps until ``frames_per_episode`` frames,
    a crash or the traffic's duration; the frame budget cuts the last episode.
    The simulation is released when the iterator is exhausted or closed.
    """
    if not isinstance(config, SandboxConfig):
        raise ConfigError(f"config must be a SandboxConfig, got {type(config).__name__}")
    traffic, sensors = _simulation(config)
    try:
        count = 0
        episode = 0
        while count < config.frames:
            limit = min(config.frames_per_episode, config.frames - count)
            for captured in _episode_frames(traffic, sensors, config, episode, count, limit):
                yield captured
                count += 1
            episode += 1
    finally:
        sensors.close()
        traffic.close()


def _simulation(config: SandboxConfig) -> tuple[Traffic, SensorSuite]:
    """A fresh traffic simulation and sensor suite for ``config`` (closed by the caller)."""
    traffic = Traffic(config.traffic)
    try:
        sensors = SensorSuite(config.scene, config.camera, config.lidar, config.rig)
    except BaseException:
        traffic.close()
        raise
    return traffic, sensors


# --- the output folder -----------------------------------------------------------------

DATASET_ENTRIES = {
    "training": {"image_2", "velodyne", "calib", "label_2"},
    "meta": None,
    "ImageSets": {f"{name}.txt" for name in SPLITS},
}
"""What a dataset written by ``generate`` holds at its top level (and one level below,
where a set is given): ``--overwrite`` replaces only a folder made of these."""


def _foreign_entries(out: Path) -> list[str]:
    """Entries of the folder ``out`` that a dataset written by ``generate`` never holds."""
    foreign = []
    for entry in sorted(out.iterdir()):
        if entry.name not in DATASET_ENTRIES or not entry.is_dir():
            foreign.append(entry.name)
            continue
        allowed = DATASET_ENTRIES[entry.name]
        if allowed is not None:
            foreign += [
                f"{entry.name}/{e.name}" for e in sorted(entry.iterdir()) if e.name not in allowed
            ]
    return foreign


def _check_writable(out: Path) -> None:
    """DataError unless the nearest existing folder at or above ``out`` can be written."""
    for folder in (out.absolute(), *out.absolute().parents):
        if folder.exists():
            if not folder.is_dir():
                raise DataError(f"out_dir {str(out)!r}: {str(folder)!r} is a file")
            break
    if not os.access(folder, os.W_OK | os.X_OK):
        raise DataError(f"out_dir {str(out)!r}: the folder {str(folder)!r} is not writable")
    try:
        # os.access says yes to root on a read-only file system: try for real.
        fd, probe = tempfile.mkstemp(prefix=".mcff-write-test-", dir=folder)
    except OSError as exc:
        raise DataError(f"out_dir {str(out)!r}: cannot write in {str(folder)!r}: {exc}") from None
    os.close(fd)
    os.unlink(probe)


def check_out_dir(out_dir: str | Path, overwrite: bool) -> Path:
    """``out_dir`` as a Path, or DataError (naming ``out_dir``) if it cannot be written.

    Refused: a path that is a file or lies below one, a folder that cannot be
    written (nor the nearest existing one above it), a non-empty folder
    unless ``overwrite``, and, even with ``overwrite``, a folder holding
    anything that is not part of a dataset this module writes
    (``DATASET_ENTRIES``), so that ``--overwrite`` never deletes unrelated files.
    """
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise DataError(f"out_dir {str(out)!r} is a file, not a folder")
    _check_writable(out)
    if out.is_dir() and any(out.iterdir()):
        if not overwrite:
            raise DataError(
                f"out_dir {str(out)!r} is not empty; "
                "pass overwrite=True (--overwrite) to replace it"
            )
        foreign = _foreign_entries(out)
        if foreign:
            raise DataError(
                f"out_dir {str(out)!r} holds {', '.join(foreign[:5])}"
                f"{' ...' if len(foreign) > 5 else ''}, which is not part of a sandbox dataset: "
                "refusing to overwrite it (move it away, or choose another folder)"
            )
    return out


def lock_path(out: Path) -> Path:
    """The lock file of ``out``: hidden, beside it (``.NAME.lock``)."""
    return out.absolute().parent / f".{out.name}.lock"


@contextlib.contextmanager
def _out_lock(out: Path) -> Iterator[None]:
    """Hold an exclusive ``flock`` on ``lock_path(out)``; DataError if another run holds it.

    The lock file is removed while still locked at the end; a run that opened
    the old file meanwhile finds, once it has its lock, that the path no longer
    names that file, and tries again with the new one.
    """
    path = lock_path(out)
    for _ in range(3):
        handle = open(path, "a")
        try:
            fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.close()
            raise DataError(
                f"out_dir {str(out)!r}: another run is writing it (it holds {str(path)!r})"
            ) from None
        try:
            current = os.stat(path).st_ino
        except FileNotFoundError:
            current = None
        if current == os.fstat(handle.fileno()).st_ino:
            break
        handle.close()  # the lock of a file its holder had already removed
    else:
        raise DataError(f"out_dir {str(out)!r}: could not take the lock {str(path)!r}")
    try:
        yield
    finally:
        path.unlink(missing_ok=True)
        handle.close()  # releases the lock


class _TerminatedError(SystemExit):
    """SIGTERM during ``generate`` outside the ``mcff`` CLI: exit 143 after the cleanup."""


@contextlib.contextmanager
def _exit_on_sigterm() -> Iterator[None]:
    """Turn SIGTERM into an exception (so the cleanup runs) when nobody else handles it."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.getsignal(signal.SIGTERM)
    if previous is not signal.SIG_DFL:
        yield  # the caller (e.g. the mcff CLI) has its own handler
        return

    def handler(signum: int, frame: object) -> None:
        raise _TerminatedError(128 + signum)

    signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@contextlib.contextmanager
def _signals_ignored() -> Iterator[None]:
    """Ignore Ctrl-C and SIGTERM meanwhile (main thread only), so a cleanup is not cut short."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    saved = {s: signal.signal(s, signal.SIG_IGN) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in saved.items():
            signal.signal(s, h)


def _remove_quietly(path: Path) -> None:
    """``rmtree(path)`` that a second Ctrl-C or SIGTERM does not cut short."""
    with _signals_ignored():
        shutil.rmtree(path, ignore_errors=True)


def _swap_into_place(staging: Path, out: Path, replace: bool) -> bool:
    """Move the finished ``staging`` folder to ``out``; True when it replaced a dataset.

    ``replace`` says whether ``out`` held a dataset at the start that may be
    replaced; a non-empty ``out`` that appeared after the start (another writer
    without the lock) is refused with DataError, never replaced.
    """
    if out.is_dir() and not any(out.iterdir()):
        out.rmdir()
    if not out.exists():
        os.replace(staging, out)
        return False
    if not replace or not out.is_dir() or _foreign_entries(out):
        raise DataError(
            f"out_dir {str(out)!r} was written by someone else while this run worked: "
            "left it as it is, and this run's frames are discarded"
        )
    trash = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.absolute().parent))
    os.replace(out, trash / "old")
    try:
        os.replace(staging, out)
    except BaseException:
        os.replace(trash / "old", out)
        shutil.rmtree(trash, ignore_errors=True)
        raise
    shutil.rmtree(trash, ignore_errors=True)
    return True


def generate(
    out_dir: str | Path,
    config: SandboxConfig,
    overwrite: bool = False,
    progress: bool = True,
    workers: int = 1,
) -> SandboxSummary:
    """Write a KITTI-layout sandbox dataset of ``config.frames`` frames to ``out_dir``.

    ``workers`` (1 to ``config.frames``) processes generate whole episodes
    (``_write_frames``); the files are byte-identical for any ``workers``.

    Raises DataError before any work if ``check_out_dir`` refuses ``out_dir``
    or another run holds its lock (``lock_path``). The frames are written into
    a hidden ``.NAME.partial-*`` folder beside ``out_dir``, removed on any
    failure, Ctrl-C or SIGTERM (then exit status 143 outside the CLI); at the
    end it replaces ``out_dir`` only if ``out_dir`` held a dataset at the
    start. See the module docstring for the layout and the determinism contract.
    """
    if not isinstance(config, SandboxConfig):
        raise ConfigError(f"config must be a SandboxConfig, got {type(config).__name__}")
    check_workers(workers, config.frames)
    out = check_out_dir(out_dir, overwrite)
    out.absolute().parent.mkdir(parents=True, exist_ok=True)
    with _out_lock(out), _exit_on_sigterm():
        # Checked again under the lock: a run that finished meanwhile has filled it.
        check_out_dir(out, overwrite)
        replace = out.is_dir() and any(out.iterdir())
        start = time.perf_counter()
        staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.absolute().parent))
        try:
            episode_of_frame, difficulties, weather = _write_frames(
                staging, config, progress, workers
            )
            splits = split_episodes(int(episode_of_frame[-1]) + 1, config.split_fractions)
            for k, name in enumerate(SPLITS):
                ids = [
                    format_frame_id(int(i)) for i in np.flatnonzero(splits[episode_of_frame] == k)
                ]
                write_split(staging, name, ids)
            # mkdtemp makes the folder private; a dataset is as readable as any other output.
            staging.chmod(0o755)
            replaced = _swap_into_place(staging, out, replace)
        except BaseException:
            _remove_quietly(staging)
            raise
    elapsed = time.perf_counter() - start

    difficulty = Counter(int(d) for levels in difficulties for d in levels)
    names = {0: "easy", 1: "moderate", 2: "hard", -1: "none"}
    return SandboxSummary(
        out_dir=str(out),
        frames=config.frames,
        episodes=len(splits),
        objects=sum(len(levels) for levels in difficulties),
        split_frames={
            name: int(np.sum(splits[episode_of_frame] == k)) for k, name in enumerate(SPLITS)
        },
        split_episodes={name: int(np.sum(splits == k)) for k, name in enumerate(SPLITS)},
        difficulty_counts={names[k]: difficulty.get(k, 0) for k in (0, 1, 2, -1)},
        weather_frames=dict(sorted(Counter(weather).items())),
        elapsed_s=elapsed,
        replaced=replaced,
    )


def check_workers(workers: int, frames: int) -> None:
    """ConfigError unless ``workers`` is an integer in [1, ``frames``]."""
    if (
        isinstance(workers, bool)
        or not isinstance(workers, (int, np.integer))
        or not 1 <= workers <= frames
    ):
        raise ConfigError(
            f"workers must be an integer in [1, {frames}] (at most one per frame), got {workers!r}"
        )


def _write_frames(
    root: Path, config: SandboxConfig, progress: bool, workers: int = 1
) -> tuple[np.ndarray, list[np.ndarray], list[str]]:
    """Write every frame of ``iter_frames(config)`` under ``root``, with ``workers`` processes.

    Returns the (frames,) episode index of each frame, the (objects,)
    difficulty levels of each frame and the weather presets, in frame order.
    """
    if workers > 1:
        return _write_frames_in_workers(root, config, progress, workers)
    episodes: list[int] = []
    difficulties: list[np.ndarray] = []
    weather: list[str] = []
    with tqdm(total=config.frames, desc="sandbox", unit="frame", disable=not progress) as bar:
        frames = iter_frames(config)
        try:
            for captured in frames:
                write_frame(root, captured.frame)
                episodes.append(captured.episode)
                difficulties.append(np.asarray(captured.truth.difficulty))
                assert captured.frame.meta is not None
                weather.append(captured.frame.meta.weather)
                bar.update(1)
        finally:
            frames.close()
    return np.array(episodes, dtype=np.int64), difficulties, weather


# --- workers ---------------------------------------------------------------------------
#
# Episodes are independent given their index (``_episode_frames``), but how many
# frames an episode has (a crash, the traffic's duration) is known only once it ran,
# and so are the global numbers of the frames after it. So a worker writes one whole
# episode at a time, numbered from 0, into its own folder below the staging folder;
# the parent, in episode order, renames the frames to their global numbers and cuts
# the episode that crosses the frame budget; between two placements it writes an
# episode itself. Only episodes that are surely needed are handed out (even if every
# episode before ran to ``frames_per_episode``, the budget is not reached), so none
# is computed in vain, and what is written does not depend on the number of workers
# nor on the order they finish in.

_WORKER_SIMULATION: tuple[SandboxConfig, Traffic, SensorSuite] | None = None
"""A worker process's simulation, built once by ``_worker_start``."""

_SINGLE_THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def _worker_start(config: SandboxConfig) -> None:
    """A worker process's initializer: its own simulation, one thread, no Ctrl-C."""
    global _WORKER_SIMULATION
    # Ctrl-C reaches the whole process group: the parent stops the workers itself.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)
    traffic, sensors = _simulation(config)
    _WORKER_SIMULATION = (config, traffic, sensors)


def _worker_episode(
    folder: str, episode: int, limit: int
) -> tuple[int, list[np.ndarray], list[str]]:
    """In a worker process: ``_write_episode`` with the process's simulation."""
    assert _WORKER_SIMULATION is not None, "_worker_start runs first"
    config, traffic, sensors = _WORKER_SIMULATION
    return _write_episode(traffic, sensors, config, Path(folder), episode, limit)


def _write_episode(
    traffic: Traffic,
    sensors: SensorSuite,
    config: SandboxConfig,
    folder: Path,
    episode: int,
    limit: int,
) -> tuple[int, list[np.ndarray], list[str]]:
    """Write up to ``limit`` frames of ``episode`` into ``folder``, numbered from 0.

    Returns the frames written, their difficulty levels and their weather.
    """
    difficulties: list[np.ndarray] = []
    weather: list[str] = []
    for captured in _episode_frames(traffic, sensors, config, episode, 0, limit):
        write_frame(folder, captured.frame)
        difficulties.append(np.asarray(captured.truth.difficulty))
        assert captured.frame.meta is not None
        weather.append(captured.frame.meta.weather)
    return len(weather), difficulties, weather


@contextlib.contextmanager
def _single_thread_env() -> Iterator[None]:
    """Set the thread-count variables to 1 meanwhile: what spawned workers start with.

    The libraries already loaded in this process read them at load time, so
    only the workers (fresh interpreters) are affected.
    """
    saved = {name: os.environ.get(name) for name in _SINGLE_THREAD_ENV}
    os.environ.update({name: "1" for name in _SINGLE_THREAD_ENV})
    try:
        yield
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


def _stop_workers(executor: ProcessPoolExecutor) -> None:
    """Kill the workers now (their episodes are discarded) and wait until they are gone.

    ``shutdown`` alone would let the running episodes finish, writing into a
    staging folder that is about to be removed.
    """
    with _signals_ignored():
        processes = list((executor._processes or {}).values())
        executor.shutdown(wait=False, cancel_futures=True)
        for process in processes:
            process.terminate()
        for process in processes:
            process.join()


def _move_episode(source: Path, root: Path, first_frame: int, count: int) -> None:
    """Rename frames ``0 .. count - 1`` of the episode folder ``source`` to ``first_frame + k``."""
    for k in range(count):
        old = frame_paths(source, format_frame_id(k))
        new = frame_paths(root, format_frame_id(first_frame + k))
        for name in (f.name for f in dataclasses.fields(old)):
            src, dst = getattr(old, name), getattr(new, name)
            if src.exists():
                dst.parent.mkdir(parents=True, exist_ok=True)
                os.replace(src, dst)


def _write_frames_in_workers(
    root: Path, config: SandboxConfig, progress: bool, workers: int
) -> tuple[np.ndarray, list[np.ndarray], list[str]]:
    """``_write_frames`` with this process and ``workers - 1`` spawned ones, an episode a task.

    This process writes episodes too (between placing the others' episodes),
    which saves a worker's start (its imports and its simulation) over a pool
    of ``workers`` processes beside an idle parent.
    """
    scratch = root / ".episodes"
    fpe = config.frames_per_episode
    lengths: list[int] = []  # of the episodes handed out, in order; -1 while running
    done: dict[int, tuple[int, list[np.ndarray], list[str]]] = {}
    episodes: list[int] = []
    difficulties: list[np.ndarray] = []
    weather: list[str] = []
    placed = 0  # frames renamed into place, episodes 0 .. next_episode - 1

    def next_limit() -> int:
        """Frames the next episode may write; 0 if the budget may be reached without it."""
        if sum(fpe if n < 0 else n for n in lengths) >= config.frames:
            return 0
        return min(fpe, config.frames - sum(1 if n < 0 else n for n in lengths))

    next_episode = 0
    context = multiprocessing.get_context("spawn")  # no pybullet state shared by fork
    with (
        tqdm(total=config.frames, desc="sandbox", unit="frame", disable=not progress) as bar,
        _single_thread_env(),
    ):
        executor = ProcessPoolExecutor(
            workers - 1, mp_context=context, initializer=_worker_start, initargs=(config,)
        )
        traffic: Traffic | None = None
        sensors: SensorSuite | None = None
        try:
            running: dict[Future, int] = {}  # the workers' episodes
            while placed < config.frames:
                # Keep every worker busy, and one episode queued so none waits for this process.
                while len(running) < workers and next_limit() > 0:
                    episode, limit = len(lengths), next_limit()
                    future = executor.submit(
                        _worker_episode, str(scratch / f"{episode:06d}"), episode, limit
                    )
                    running[future] = episode
                    lengths.append(-1)
                if next_limit() > 0:
                    # This process's share: the next episode nobody has yet.
                    if traffic is None or sensors is None:
                        traffic, sensors = _simulation(config)
                    episode, limit = len(lengths), next_limit()
                    lengths.append(-1)
                    done[episode] = _write_episode(
                        traffic, sensors, config, scratch / f"{episode:06d}", episode, limit
                    )
                    lengths[episode] = done[episode][0]
                    finished = wait(running, timeout=0).done
                else:
                    finished = wait(running, return_when=FIRST_COMPLETED).done
                for future in finished:
                    episode = running.pop(future)
                    try:
                        done[episode] = future.result()
                    except BrokenProcessPool:
                        raise DataError(
                            f"a sandbox worker process died (killed, or out of memory) "
                            f"while writing episode {episode}: nothing was written"
                        ) from None
                    lengths[episode] = done[episode][0]
                while next_episode in done and placed < config.frames:
                    count, levels, presets = done.pop(next_episode)
                    keep = min(count, config.frames - placed)
                    _move_episode(scratch / f"{next_episode:06d}", root, placed, keep)
                    episodes += [next_episode] * keep
                    difficulties += levels[:keep]
                    weather += presets[:keep]
                    placed += keep
                    bar.update(keep)
                    next_episode += 1
        except BaseException:
            _stop_workers(executor)
            raise
        finally:
            if sensors is not None:
                sensors.close()
            if traffic is not None:
                traffic.close()
        executor.shutdown(wait=True)
    shutil.rmtree(scratch, ignore_errors=True)
    return np.array(episodes, dtype=np.int64), difficulties, weather
