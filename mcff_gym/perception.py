"""Perception of MCFFDrive-v0: a captured frame -> ``Detections``, optionally ACI-calibrated.

Modes:

- ``"mcff"``: ``detector.detect.MCFFDetector.detect(frame)`` with the
  configured stored calibrator.
- ``"oracle"``: the frame's ground-truth labels as detections with
  zero-width bounds (``lower = upper = corners``), NMI 1, MAU 0, score 1.
- ``"blind"``: as ``"mcff"``; the observation builder zeroes the
  uncertainty features.

Ground truth of the step (the camera-visible vehicles' labels) is matched
to the detections greedily by score at 3D IoU ``>= match_iou``
(``detector.metrics.uncertainty.match_detections``); coverage is measured on the
matched pairs.

Online calibration (``online_calibration=True``): adaptive conformal
inference (Gibbs & Candes 2021, ``detector.conformal.calibrators.AdaptiveConformal``,
box-wise scores) widens or narrows each step's bounds ``[lo, hi]`` to
``[lo - q_t w, hi + q_t w]`` *before* the step's ground truth is seen, then
updates ``alpha_t`` from the matched objects' coverage. Its score set starts
from the checkpoint's stored ACI state (``calibrators["adaptive"]``) when
there is one; otherwise the bounds pass through unchanged until
``min_calibration_size(alpha)`` matched objects have been seen in the
episode, which then form the initial score set. The score set is a running
window of the latest ``aci_window`` scores. The state restarts at every
``reset``, so that an episode depends only on its seed and actions.
Widened bounds are capped at ``ACI_MAX_HALF_WIDTH_M`` from the mean corners,
so that an infinite ``q_t`` stays finite.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from detector.boxes.geometry import boxes_to_corners
from detector.conformal.calibrators import AdaptiveConformal, load_calibrator, min_calibration_size
from detector.frames import Detections, Frame, ObjectLabels
from detector.metrics.uncertainty import coverage, match_detections

if TYPE_CHECKING:
    from detector.detect import MCFFDetector
    from mcff_gym.drive_config import DriveConfig

ACI_MAX_HALF_WIDTH_M = 100.0
"""Cap on ``|bound - mean corner|`` after ACI widening, metres (the detector's own cap)."""
ACI_STATE_KEY = "adaptive"
"""Checkpoint ``calibrators`` key of a stored ACI state (an ``AdaptiveConformal`` state dict)."""


def oracle_detections(labels: ObjectLabels) -> Detections:
    """Ground-truth labels -> ``Detections`` with zero-width bounds, NMI 1, MAU 0, score 1."""
    boxes = labels.boxes
    corners = boxes_to_corners(boxes)
    n = len(labels)
    return Detections(
        boxes=boxes,
        corners=corners,
        lower=corners.copy(),
        upper=corners.copy(),
        bbox=labels.bbox.copy(),
        score=np.ones(n),
        nmi=np.ones(n),
        mau=np.zeros(n),
    )


def cap_bounds(
    corners: np.ndarray, lower: np.ndarray, upper: np.ndarray, max_half_width_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """(K, 8, 3) bounds clipped to within ``max_half_width_m`` of ``corners`` (infinities too)."""
    lo = np.clip(lower, corners - max_half_width_m, corners + max_half_width_m)
    hi = np.clip(upper, corners - max_half_width_m, corners + max_half_width_m)
    return lo, hi


@dataclass(frozen=True)
class PerceptionResult:
    """One step's perception.

    ``detections`` camera frame, final bounds; ``match`` (K,) matched
    ground-truth row of each detection (-1 none); ``coverage`` fraction of
    the matched ground-truth corner coordinates inside the bounds (None when
    nothing matched); ``alpha_t`` ACI's working miscoverage (None without
    ACI); ``timings_ms`` ``detector`` and ``coverage`` (matching, ACI, coverage) milliseconds;
    ``detector_timings_ms`` the detector's own stages (empty for the oracle).
    """

    detections: Detections
    match: np.ndarray
    coverage: float | None
    alpha_t: float | None
    timings_ms: dict[str, float]
    detector_timings_ms: dict[str, float] = field(default_factory=dict)


class Perception:
    """Detections per step for one env (one detector instance per env / worker)."""

    def __init__(self, config: DriveConfig) -> None:
        self.config = config
        self.mode = config.perception
        self.detector: MCFFDetector | None = None
        self._stored_aci: dict[str, Any] | None = None
        if self.mode != "oracle":
            # torch loads here, not at ``import mcff_gym``.
            from detector.detect import DetectorConfig, MCFFDetector

            self.detector = MCFFDetector.from_checkpoint(
                config.detector_checkpoint,
                config=DetectorConfig(
                    calibration=config.calibration,  # type: ignore[arg-type]
                    num_threads=config.detector_threads,
                ),
                lidar_overrides=config.detector_lidar,
            )
            state = self.detector.calibrators.get(ACI_STATE_KEY)
            self._stored_aci = dict(state) if state is not None else None
        self.reset()

    def reset(self) -> None:
        """A new episode: ACI back to its initial state, running coverage cleared."""
        self._aci: AdaptiveConformal | None = None
        self._warmup: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self._boxes_matched = 0
        self._boxes_covered = 0
        if self.config.online_calibration and self._stored_aci is not None:
            stored = load_calibrator(self._stored_aci)
            if not isinstance(stored, AdaptiveConformal):
                raise ValueError(
                    f"checkpoint calibrators[{ACI_STATE_KEY!r}] is a {stored.kind}, "
                    "expected adaptive_conformal"
                )
            self._aci = self._new_aci().restart_from(stored)

    def _new_aci(self) -> AdaptiveConformal:
        cfg = self.config
        return AdaptiveConformal(alpha=cfg.aci_alpha, gamma=cfg.aci_gamma, window=cfg.aci_window)

    @property
    def running_coverage(self) -> float | None:
        """Fraction of the episode's matched boxes covered in all 24 coordinates, or None."""
        if self._boxes_matched == 0:
            return None
        return self._boxes_covered / self._boxes_matched

    def detect(self, frame: Frame) -> tuple[Detections, dict[str, float]]:
        """The mode's detections of ``frame`` and the detector's stage timings (ms)."""
        if self.mode == "oracle":
            labels = frame.labels if frame.labels is not None else ObjectLabels.empty()
            return oracle_detections(labels), {}
        assert self.detector is not None
        timed = self.detector.detect_timed(frame)
        return timed.detections, timed.timings.as_dict()

    def perceive(self, frame: Frame, truth_corners: np.ndarray) -> PerceptionResult:
        """Detect, (ACI-)calibrate and score one frame against its ground truth.

        ``truth_corners`` (G, 8, 3) ground-truth corners in the rectified
        camera frame, in the rows of ``frame.labels``.
        """
        t0 = time.perf_counter()
        detections, detector_ms = self.detect(frame)
        t1 = time.perf_counter()
        labels = frame.labels if frame.labels is not None else ObjectLabels.empty()
        match = match_detections(
            detections.boxes, detections.score, labels.boxes, self.config.match_iou
        )
        alpha_t = None
        if self.config.online_calibration:
            detections, alpha_t = self._online(detections, match, truth_corners)
        matched = match >= 0
        step_coverage: float | None = None
        if matched.any():
            y = truth_corners[match[matched]]
            lo, hi = detections.lower[matched], detections.upper[matched]
            step_coverage, _ = coverage(y, lo, hi)
            inside = ((y >= lo) & (y <= hi)).reshape(len(y), 24).all(axis=1)
            self._boxes_matched += len(y)
            self._boxes_covered += int(inside.sum())
        t2 = time.perf_counter()
        return PerceptionResult(
            detections=detections,
            match=match,
            coverage=step_coverage,
            alpha_t=alpha_t,
            timings_ms={"detector": 1e3 * (t1 - t0), "coverage": 1e3 * (t2 - t1)},
            detector_timings_ms=detector_ms,
        )

    def _online(
        self, detections: Detections, match: np.ndarray, truth_corners: np.ndarray
    ) -> tuple[Detections, float | None]:
        """ACI: this step's bounds from ``alpha_t``, then the update from ground truth."""
        matched = match >= 0
        raw_lower, raw_upper = detections.lower, detections.upper
        if self._aci is not None and len(detections):
            lower, upper = self._aci.interval(raw_lower, raw_upper)
            lower, upper = cap_bounds(detections.corners, lower, upper, ACI_MAX_HALF_WIDTH_M)
            detections = detections.with_bounds(lower, upper)
        if matched.any():
            y = truth_corners[match[matched]]
            if self._aci is not None:
                self._aci.observe(raw_lower[matched], raw_upper[matched], y)
            else:
                self._warmup.append((raw_lower[matched], raw_upper[matched], y))
                if sum(len(w[2]) for w in self._warmup) >= min_calibration_size(
                    self.config.aci_alpha
                ):
                    aci = self._new_aci()
                    with warnings.catch_warnings():
                        # The size check above is the one fit() warns about.
                        warnings.simplefilter("ignore")
                        aci.fit(*(np.concatenate(part) for part in zip(*self._warmup, strict=True)))
                    self._aci = aci
                    self._warmup = []
        return detections, (self._aci.alpha_t if self._aci is not None else None)
