"""Frame-to-frame association of detections, for a relative-velocity estimate per object.

Detections carry no identity, so the tracker associates each step's box
centres (ego frame: x forward, y left, metres) with the previous step's:

1. The previous centres are moved into the current ego frame's axes by the
   ego's yaw change (the ego knows its own heading), and advanced by their
   last velocity estimate (constant relative velocity), giving predictions.
2. Greedy nearest-centre matching: all (track, detection) pairs by
   ascending distance; a pair is taken when both are still free and the
   distance is within the track's gate: ``gate_m`` for a track with a
   velocity estimate, ``gate_m + newborn_speed_mps * dt`` for a track seen
   once (its motion is unknown, so the gate allows any plausible relative
   speed).
3. The relative velocity of a matched detection is its displacement over
   ``dt``: ``(p_t - R(yaw_{t-1} - yaw_t) p_{t-1}) / dt``, i.e. the other
   vehicle's velocity minus the ego's, in the current ego axes (m/s).
   Unmatched detections start new tracks with velocity 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from detector.errors import ConfigError


@dataclass(frozen=True)
class TrackerConfig:
    """Gates of the nearest-centre association."""

    gate_m: float = 3.0
    """Largest distance between a predicted and a detected centre, metres, > 0."""
    newborn_speed_mps: float = 15.0
    """Relative speed allowed for a track seen once (widens its gate by this times dt), >= 0."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.gate_m) and self.gate_m > 0):
            raise ConfigError(f"TrackerConfig.gate_m must be finite and > 0, got {self.gate_m!r}")
        if not (math.isfinite(self.newborn_speed_mps) and self.newborn_speed_mps >= 0):
            raise ConfigError(
                "TrackerConfig.newborn_speed_mps must be finite and >= 0, "
                f"got {self.newborn_speed_mps!r}"
            )


def rotate_2d(points: np.ndarray, angle_rad: float) -> np.ndarray:
    """(N, 2) points rotated counter-clockwise by ``angle_rad`` -> (N, 2)."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    return np.stack([c * points[:, 0] - s * points[:, 1], s * points[:, 0] + c * points[:, 1]], 1)


def greedy_match(distance: np.ndarray, gate: np.ndarray) -> np.ndarray:
    """(T, D) distances and (T,) gates -> (D,) matched track index per detection, -1 if none.

    Pairs are taken by ascending distance (stable on ties: lower track, then
    detection index first) while both are free and ``distance <= gate[track]``.
    """
    n_tracks, n_dets = distance.shape
    match = np.full(n_dets, -1, dtype=np.int64)
    if n_tracks == 0 or n_dets == 0:
        return match
    order = np.argsort(distance, axis=None, kind="stable")
    track_free = np.ones(n_tracks, dtype=bool)
    for flat in order:
        t, d = divmod(int(flat), n_dets)
        if track_free[t] and match[d] < 0 and distance[t, d] <= gate[t]:
            match[d] = t
            track_free[t] = False
    return match


class Tracker:
    """Nearest-centre tracker of one episode (see the module docstring)."""

    def __init__(self, config: TrackerConfig | None = None) -> None:
        self.config = config if config is not None else TrackerConfig()
        self.reset()

    def reset(self) -> None:
        """Forget every track (a new episode)."""
        self._centres = np.zeros((0, 2))
        self._velocities = np.zeros((0, 2))
        self._has_velocity = np.zeros(0, dtype=bool)
        self._yaw: float | None = None

    def update(self, centres_m: np.ndarray, ego_yaw_rad: float, dt_s: float) -> np.ndarray:
        """(N, 2) ego-frame centres of this step -> (N, 2) relative velocities (m/s), fresh.

        ``ego_yaw_rad`` the ego's world yaw now; ``dt_s`` > 0 seconds since the
        previous update (ignored on the first one).
        """
        centres = np.asarray(centres_m, dtype=np.float64).reshape(-1, 2)
        if not np.all(np.isfinite(centres)):
            raise ValueError("centres_m must be finite")
        velocities = np.zeros_like(centres)
        has_velocity = np.zeros(len(centres), dtype=bool)
        if self._yaw is not None and len(self._centres) and len(centres):
            if not (math.isfinite(dt_s) and dt_s > 0):
                raise ValueError(f"dt_s must be finite and > 0, got {dt_s!r}")
            turn = self._yaw - float(ego_yaw_rad)
            previous = rotate_2d(self._centres, turn)
            predicted = previous + dt_s * rotate_2d(self._velocities, turn)
            distance = np.linalg.norm(predicted[:, None, :] - centres[None, :, :], axis=-1)
            cfg = self.config
            gate = np.where(
                self._has_velocity, cfg.gate_m, cfg.gate_m + cfg.newborn_speed_mps * dt_s
            )
            match = greedy_match(distance, gate)
            matched = match >= 0
            velocities[matched] = (centres[matched] - previous[match[matched]]) / dt_s
            has_velocity = matched
        self._centres = centres.copy()
        self._velocities = velocities.copy()
        self._has_velocity = has_velocity
        self._yaw = float(ego_yaw_rad)
        return velocities
