"""The MCFF detector at inference: one :class:`~detector.frames.Frame` in,
:class:`~detector.frames.Detections` out.

Pipeline of :meth:`MCFFDetector.detect_timed` (each stage timed, see
:class:`DetectorTimings`):

1. ``proposals``: the RGB proposal network on the image (a blank image gives none);
2. ``lidar_proposals``: clusters of non-ground LiDAR points projected into the
   image, merged with the RGB ones (:func:`detector.proposals.proposal_set.merge_proposals`),
   so that a camera failure still yields objects (docs/design.md §2, "Proposals");
3. ``roi``: the deterministic RoI batch (``rng=None``) on the frame's
   non-ground points (:func:`detector.model.roi.non_ground_points`, as in training;
   the road fit and the ground removal run once per frame before the stages,
   for the LiDAR proposals and the frustums alike, and count in ``total`` only);
4. ``network``: :class:`~detector.model.mcff_net.MCFFNet` in eval mode under
   ``torch.inference_mode`` (``z = mu_joint``, Monte-Carlo free);
5. ``nms``: score, score threshold and greedy BEV NMS between the 3D boxes;
6. ``calibration``: the stored conformal calibrator of the configured kind
   widens (or narrows) the quantile corners into calibrated bounds;
7. ``condition``: the sensor-condition features of the frame
   (:func:`detector.condition.condition_features` on its points, image and the
   RGB and LiDAR proposals before merging; empty proposal sets where the
   proposal source is ``"oracle"`` or given, and no LiDAR set for ``"rgb"``)
   and, where the checkpoint holds a clear range that applies, the certified
   clear range of each corridor from them (docs/design.md §4.5).

Clear range and score threshold: a checkpoint calibrated with the clear range
(``calibrators["clear_range"]``, a
:class:`~detector.conformal.clear_range.ClearRangeEntry`) records the bounds
kind, proposal source and score threshold its guarantee was fitted with. It
applies when the detector runs with the same bounds kind and proposal source
and a ``score_threshold`` not above the fitted one; the detector then reports
only the detections scoring at least the fitted threshold ``max(config
threshold at fit time, lambda)`` (raising its own ``score_threshold`` to it:
that is the population the guarantee was fitted for) and fills
``Detections.clear_range_m`` / ``corridor_edges_m``. The shipped defaults
(``DetectorConfig()``, what ``mcff detector predict`` and the environment use
without flags) are those ``mcff detector calibrate`` fits with by default
(box-wise bounds, merged proposals, threshold 0.05), so they report at the
fitted threshold. Otherwise (an old checkpoint, another bounds kind or
proposal source, a higher threshold) the clear-range fields are empty and the
configured threshold stands. ``Detections.condition`` is filled on every frame.

Score: ``score = sigmoid(score_logit) ** (1 - w) * proposal_score ** w`` with
``w = proposal_score_weight`` (default 0.5, the geometric mean). The RoI head
judges the crop and the frustum; the proposal score carries the evidence the
proposal stage saw (the heatmap peak, or a LiDAR cluster's point count) that a
fixed-size crop may lose. ``w = 0`` ranks by the network alone.

Bounds: calibrated ``[lower, upper]`` are widened where needed to contain the
mean corners (a calibrator with a negative offset may shrink an interval past
them); widening only adds coverage, so the conformal guarantee stands. An
infinite conformal offset (a calibration set too small for alpha) is capped at
``max_half_width_m`` around the mean corners so that everything downstream stays
finite; such bounds carry no information and the calibrator warned at fit time.
Rows with any non-finite network output are dropped (counted in
``DetectorTimings.dropped_nonfinite``), so the result never holds NaN.

Both networks run as frozen TorchScript graphs by default
(``DetectorConfig.frozen_graphs``, :mod:`detector.model.frozen`): bit-identical to
the eager modules, with less Python dispatch per frame. They are copies made
at construction; ``MCFFDetector.model`` stays the eager network. The graphs are
made once per process and weights and shared by every detector of those
weights (:func:`detector.model.frozen.cached`), and construction runs under
``DetectorConfig.num_threads`` as detection does (see that module: tracing at
torch's default thread count leaves a process unsafe to fork).
"""

from __future__ import annotations

import os
import time
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any, Literal, NamedTuple

import numpy as np
import torch

from detector.boxes.nms import PROPOSAL_BOX_NMS_IOU, nms_bev
from detector.condition import CONDITION_FEATURES, condition_features
from detector.conformal.calibrators import (
    CALIBRATION_KINDS,
    BoxwiseCQR,
    CalibrationKind,
    CoordinateCQR,
    MondrianCQR,
    NormalizedCQR,
    load_calibrator,
)
from detector.conformal.clear_range import CHECKPOINT_KEY as CLEAR_RANGE_KEY
from detector.conformal.clear_range import ClearRangeEntry
from detector.errors import ConfigError
from detector.frames import Detections, Frame, box_uncertainty
from detector.io.checkpoint import CheckpointError, config_from_dict, config_with, load_checkpoint
from detector.model.frozen import (
    FreezeError,
    FrozenProposalHeads,
    cached,
    state_digest,
    torch_threads,
)
from detector.model.mcff_net import MCFFNet, ModelConfig
from detector.model.roi import build_roi_batch, non_ground_points
from detector.proposals.lidar import LidarProposalConfig, estimate_ground, lidar_proposals
from detector.proposals.proposal_net import ProposalHeads, ProposalNet, ProposalNetConfig
from detector.proposals.proposal_set import Proposals, merge_proposals, oracle_proposals

ProposalSource = Literal["merged", "rgb", "lidar", "oracle"]
PROPOSAL_SOURCES: tuple[str, ...] = ("merged", "rgb", "lidar", "oracle")
CALIBRATOR_CLASSES: dict[str, type[CoordinateCQR | BoxwiseCQR | NormalizedCQR | MondrianCQR]] = {
    "coordinate": CoordinateCQR,
    "boxwise": BoxwiseCQR,
    "normalized": NormalizedCQR,
    "normalized_coordinate": NormalizedCQR,
    "mondrian": MondrianCQR,
}
"""Checkpoint key in ``calibrators`` -> calibrator class."""


@dataclass(frozen=True)
class DetectorConfig:
    """How :class:`MCFFDetector` turns a frame into detections."""

    proposals: ProposalSource = "merged"
    """``"merged"`` (RGB + LiDAR), ``"rgb"``, ``"lidar"`` or ``"oracle"`` (ground-truth
    image boxes of the frame's labels; ablations only)."""
    proposal_score_threshold: float = 0.3
    """RGB heatmap peaks below this are no proposals, in [0, 1]."""
    max_proposals: int = 20
    """Most RGB proposals per frame, >= 1."""
    proposal_box_nms_iou: float | None = PROPOSAL_BOX_NMS_IOU
    """How the RGB heatmap's cells become proposals: a value in [0, 1], every cell over
    the threshold with greedy 2D NMS of the decoded boxes at that IoU, which keeps a
    near car whose centre cell neighbours a far car's (the car ahead in the ego's
    lane, below the cars further on); ``None``, the 3 x 3 local maxima of CenterNet,
    which drop it (``ProposalNet.decode``; docs/detector.md, Pipeline). A checkpoint's
    calibration holds for the setting it was calibrated with; loading a calibrated
    checkpoint under another warns (``MCFFDetector._check_decoding``)."""
    merge_iou: float = 0.5
    """2D IoU above which a LiDAR proposal confirms an RGB one, in [0, 1]."""
    score_threshold: float = 0.05
    """Detections scoring below this are dropped, in [0, 1]."""
    nms_iou_bev: float = 0.1
    """BEV IoU above which the lower-scored of two 3D boxes is suppressed, in [0, 1]
    (1 disables NMS). Cars do not overlap on the road, so the default is low."""
    proposal_score_weight: float = 0.5
    """Exponent ``w`` of the proposal score in the detection score, in [0, 1]."""
    calibration: CalibrationKind = "boxwise"
    """Stored calibrator giving the bounds: ``"coordinate"``, ``"boxwise"``,
    ``"normalized"`` / ``"normalized_coordinate"`` (normalised CQR, box-wise or
    per coordinate: the correction scales with each box's own raw width),
    ``"mondrian"``, or ``"none"`` (the raw quantile corners)."""
    max_half_width_m: float = 100.0
    """Cap on ``|bound - mean corner|``, metres, > 0 (only reached by infinite offsets)."""
    num_threads: int | None = None
    """torch intra-op threads while detecting (a process-wide setting); None leaves it."""
    frozen_graphs: bool = True
    """Run the networks as frozen TorchScript graphs (:mod:`detector.model.frozen`; the
    same outputs, less dispatch per frame); False runs the eager modules."""

    def __post_init__(self) -> None:
        if self.proposals not in PROPOSAL_SOURCES:
            raise ConfigError(
                f"DetectorConfig.proposals must be one of {PROPOSAL_SOURCES}, "
                f"got {self.proposals!r}"
            )
        if self.calibration not in CALIBRATION_KINDS:
            raise ConfigError(
                f"DetectorConfig.calibration must be one of {CALIBRATION_KINDS}, "
                f"got {self.calibration!r}"
            )
        for name in (
            "proposal_score_threshold",
            "merge_iou",
            "score_threshold",
            "nms_iou_bev",
            "proposal_score_weight",
        ):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ConfigError(f"DetectorConfig.{name} must lie in [0, 1], got {value}")
        iou = self.proposal_box_nms_iou
        if iou is not None and not (
            isinstance(iou, float | int) and not isinstance(iou, bool) and 0.0 <= iou <= 1.0
        ):
            raise ConfigError(
                f"DetectorConfig.proposal_box_nms_iou must be None or lie in [0, 1], got {iou!r}"
            )
        if isinstance(self.max_proposals, bool) or self.max_proposals < 1:
            raise ConfigError(
                f"DetectorConfig.max_proposals must be an int >= 1, got {self.max_proposals}"
            )
        if not (np.isfinite(self.max_half_width_m) and self.max_half_width_m > 0):
            raise ConfigError(
                f"DetectorConfig.max_half_width_m must be finite and > 0, "
                f"got {self.max_half_width_m}"
            )
        if self.num_threads is not None and (
            isinstance(self.num_threads, bool) or self.num_threads < 1
        ):
            raise ConfigError(
                f"DetectorConfig.num_threads must be None or an int >= 1, got {self.num_threads}"
            )
        if not isinstance(self.frozen_graphs, bool):
            raise ConfigError(
                f"DetectorConfig.frozen_graphs must be True or False, got {self.frozen_graphs!r}"
            )


@dataclass(frozen=True)
class DetectorTimings:
    """Wall-clock milliseconds of one :meth:`MCFFDetector.detect_timed` call, per stage.

    ``total_ms`` spans the whole call (so it includes the small glue between
    stages). ``num_proposals`` entered the network; ``dropped_nonfinite`` rows
    were dropped for a non-finite output.
    """

    proposals_ms: float = 0.0
    lidar_proposals_ms: float = 0.0
    roi_ms: float = 0.0
    network_ms: float = 0.0
    nms_ms: float = 0.0
    calibration_ms: float = 0.0
    condition_ms: float = 0.0
    total_ms: float = 0.0
    num_proposals: int = 0
    dropped_nonfinite: int = 0

    def as_dict(self) -> dict[str, float]:
        return {f.name: float(getattr(self, f.name)) for f in fields(self)}


STAGES: tuple[str, ...] = (
    "proposals",
    "lidar_proposals",
    "roi",
    "network",
    "nms",
    "calibration",
    "condition",
    "total",
)
"""Stage names; ``DetectorTimings.<stage>_ms`` holds each."""


class TimedDetections(NamedTuple):
    detections: Detections
    timings: DetectorTimings


class RawOutput(NamedTuple):
    """Uncalibrated network outputs for K proposals (numpy, float64).

    ``boxes`` (K, 7) camera frame; ``corners``, ``q_lo``, ``q_hi`` (K, 8, 3)
    camera frame, metres; ``network_score`` (K,) ``sigmoid(score_logit)``;
    ``nmi`` (K,) raw (unclipped) NMI; ``point_count`` (K,) frustum points.
    """

    boxes: np.ndarray
    corners: np.ndarray
    q_lo: np.ndarray
    q_hi: np.ndarray
    network_score: np.ndarray
    nmi: np.ndarray
    point_count: np.ndarray


def finalise_bounds(
    corners: np.ndarray, lower: np.ndarray, upper: np.ndarray, max_half_width_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """(K, 8, 3) bounds -> bounds containing ``corners`` and within ``max_half_width_m``.

    ``lower <= corners <= upper`` after widening; then ``corners - cap <= lower``
    and ``upper <= corners + cap``; infinities become the cap.
    """
    lo = np.minimum(np.maximum(lower, corners - max_half_width_m), corners)
    hi = np.maximum(np.minimum(upper, corners + max_half_width_m), corners)
    return lo, hi


def _decoding_name(box_nms_iou: object) -> str:
    return "3 x 3 peaks" if box_nms_iou is None else f"box NMS {box_nms_iou}"


def _timer() -> float:
    return time.perf_counter() * 1e3


class MCFFDetector:
    """The trained detector (both networks, LiDAR proposal settings, calibrators).

    Build with :meth:`from_checkpoint`. ``detect`` never mutates the frame and
    is deterministic for a given frame; ``last_timings`` holds the stage
    timings of the latest call.
    """

    def __init__(
        self,
        model: MCFFNet,
        proposal_net: ProposalNet,
        lidar_config: LidarProposalConfig,
        calibrators: dict[str, Any] | None = None,
        config: DetectorConfig | None = None,
        source: str = "<memory>",
    ) -> None:
        self.config = DetectorConfig() if config is None else config
        self.source = source
        self.model = model.eval()
        self.lidar_config = lidar_config
        self.calibrators = dict(calibrators or {})
        self.calibrator = self._pick_calibrator(self.config.calibration)
        self.clear_range = self._load_clear_range()
        self.calibration_record: Mapping[str, Any] | None = None
        """The checkpoint's ``meta["calibration"]`` (None: none recorded, or built in memory)."""
        with torch_threads(self.config.num_threads):
            # Batch norms folded once: the same outputs as eval mode, faster per frame.
            self.proposal_net = proposal_net.fused()
            self._set_networks()
        self.last_timings = DetectorTimings()

    def _set_networks(self) -> None:
        """What ``detect`` runs: the frozen copies (``config.frozen_graphs``) or the
        eager modules; a network that cannot be frozen runs eager, with a warning.

        The frozen graphs come from the process's cache, keyed by the weights'
        digest, the network's config and the thread count, and are made under
        ``config.num_threads`` (module docstring)."""
        self._mcff: MCFFNet = self.model
        self._proposal_heads: FrozenProposalHeads | None = None
        if not self.config.frozen_graphs:
            return
        with torch_threads(self.config.num_threads) as threads:
            mcff_key = ("mcff", state_digest(self.model), repr(self.model.config), threads)
            try:
                self._mcff = cached(mcff_key, self.model.frozen)
            except FreezeError as exc:
                warnings.warn(
                    f"{self.source}: {exc}; running it eager", RuntimeWarning, stacklevel=3
                )
            proposal_key = (
                "proposal_net",
                state_digest(self.proposal_net),
                repr(self.proposal_net.config),
                threads,
            )
            net = self.proposal_net
            self._proposal_heads = cached(
                proposal_key, lambda: FrozenProposalHeads(net, ProposalHeads)
            )

    def __getstate__(self) -> dict[str, Any]:
        # TorchScript graphs do not pickle: dropped here, rebuilt from the eager modules.
        state = self.__dict__.copy()
        del state["_mcff"], state["_proposal_heads"]
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._set_networks()

    def _pick_calibrator(
        self, kind: str
    ) -> CoordinateCQR | BoxwiseCQR | NormalizedCQR | MondrianCQR | None:
        if kind == "none":
            return None
        if kind not in self.calibrators:
            stored = sorted(self.calibrators) or "none"
            raise CheckpointError(
                f"checkpoint {self.source} has no {kind!r} calibrator (stored: {stored}); run "
                "`mcff detector calibrate` on it, or detect with calibration='none'"
            )
        try:
            calibrator = load_calibrator(self.calibrators[kind])
        except ValueError as exc:
            raise CheckpointError(
                f"checkpoint {self.source}: bad {kind!r} calibrator: {exc}"
            ) from exc
        expected = CALIBRATOR_CLASSES[kind]
        if not isinstance(calibrator, expected):
            raise CheckpointError(
                f"checkpoint {self.source}: calibrator {kind!r} is a {calibrator.kind}, "
                f"expected {expected.kind}"
            )
        return calibrator

    def _load_clear_range(self) -> ClearRangeEntry | None:
        """The stored clear range (``calibrators["clear_range"]``), None when there is none."""
        state = self.calibrators.get(CLEAR_RANGE_KEY)
        if state is None:
            return None
        try:
            entry = ClearRangeEntry.from_dict(state)
        except ValueError as exc:
            raise CheckpointError(f"checkpoint {self.source}: bad clear range: {exc}") from exc
        names = entry.calibrator.feature_names_
        if names != CONDITION_FEATURES:
            raise CheckpointError(
                f"checkpoint {self.source}: the clear range was fitted on the condition "
                f"features {list(names)}, this detector measures {list(CONDITION_FEATURES)}; "
                "recalibrate it with `mcff detector calibrate`"
            )
        return entry

    def active_clear_range(self) -> ClearRangeEntry | None:
        """The stored clear range when it applies to this configuration (module docstring)."""
        entry, cfg = self.clear_range, self.config
        if entry is None or not entry.applies(cfg.calibration, cfg.proposals, cfg.score_threshold):
            return None
        return entry

    def with_calibrators(
        self, calibrators: Mapping[str, Any], config: DetectorConfig | None = None
    ) -> MCFFDetector:
        """The same networks with other stored calibrators (and optionally another config)."""
        out = object.__new__(MCFFDetector)
        out.__dict__.update(self.__dict__)
        out.config = self.config if config is None else config
        if out.config.frozen_graphs != self.config.frozen_graphs:
            out._set_networks()
        out.calibrators = dict(calibrators)
        out.calibrator = out._pick_calibrator(out.config.calibration)
        out.clear_range = out._load_clear_range()
        out.last_timings = DetectorTimings()
        return out

    # --- construction ---------------------------------------------------------

    @classmethod
    def from_checkpoint(
        cls,
        path: str | os.PathLike[str] = "default",
        config: DetectorConfig | None = None,
        lidar_overrides: Mapping[str, Any] | None = None,
    ) -> MCFFDetector:
        """Load a checkpoint (``"default"``: the shipped one).

        ``lidar_overrides`` replaces fields of the stored LiDAR stage
        (:class:`~detector.proposals.lidar.LidarProposalConfig`, e.g.
        ``{"near_clutter_points_1m": 0.0}`` to run a checkpoint as it ran before
        that test existed); a bad name or value raises ``ValueError`` naming it.
        Raises :class:`~detector.io.checkpoint.CheckpointError` naming the file when it
        is missing, corrupt, from another version, or lacks the configured calibrator.
        """
        with torch_threads(None if config is None else config.num_threads):
            return cls._from_checkpoint(path, config, lidar_overrides)

    @classmethod
    def _from_checkpoint(
        cls,
        path: str | os.PathLike[str],
        config: DetectorConfig | None,
        lidar_overrides: Mapping[str, Any] | None,
    ) -> MCFFDetector:
        payload = load_checkpoint(path)
        where = payload["path"]
        configs, models = payload.get("configs", {}), payload.get("models", {})
        missing = [f"configs.{k}" for k in ("model", "proposal_net", "lidar") if k not in configs]
        missing += [f"models.{k}" for k in ("mcff", "proposal_net") if k not in models]
        if missing:
            raise CheckpointError(f"checkpoint {where} lacks {', '.join(missing)}")
        model_config = config_from_dict(ModelConfig, configs["model"])
        proposal_config = config_from_dict(ProposalNetConfig, configs["proposal_net"])
        lidar_config = config_from_dict(LidarProposalConfig, configs["lidar"])
        if lidar_overrides:
            lidar_config = config_with(lidar_config, lidar_overrides)
        model = MCFFNet(model_config)
        proposal_net = ProposalNet(proposal_config)
        try:
            model.load_state_dict(models["mcff"])
            proposal_net.load_state_dict(models["proposal_net"])
        except (RuntimeError, KeyError, TypeError) as exc:
            raise CheckpointError(
                f"checkpoint {where}: weights do not fit the stored configs: {exc}"
            ) from exc
        detector = cls(
            model,
            proposal_net,
            lidar_config,
            calibrators=payload.get("calibrators", {}),
            config=config,
            source=where,
        )
        record = payload.get("meta", {}).get("calibration")
        if isinstance(record, Mapping):
            detector.calibration_record = record
        detector._check_decoding()
        return detector

    def _check_decoding(self) -> None:
        """Warn when the RGB decoding differs from the one the bounds were calibrated with.

        The bounds and the clear range are fitted on the proposals one decoding makes;
        under another their level is not the one calibrated. Ablations may want that,
        so it is a warning, not an error; uncalibrated runs (``calibration="none"``, as
        ``calibrate`` itself loads) are not checked."""
        if self.calibration_record is None or self.config.calibration == "none":
            return
        # Calibrations from before the box NMS existed ran the 3 x 3 peaks (None).
        recorded = self.calibration_record.get("proposal_box_nms_iou")
        wanted = self.config.proposal_box_nms_iou
        if recorded != wanted:  # None (the peaks) equals only None; 0.5 == 0.5
            warnings.warn(
                f"checkpoint {self.source} was calibrated with RGB decoding "
                f"{_decoding_name(recorded)} (proposal_box_nms_iou), but runs with "
                f"{_decoding_name(wanted)}: its bounds and clear "
                "range do not hold at their calibrated level; recalibrate, or set "
                f"DetectorConfig(proposal_box_nms_iou={recorded!r})",
                stacklevel=3,
            )

    def with_config(self, config: DetectorConfig) -> MCFFDetector:
        """The same networks and calibrators under another :class:`DetectorConfig`."""
        out = object.__new__(MCFFDetector)
        out.__dict__.update(self.__dict__)
        out.config = config
        out.calibrator = self._pick_calibrator(config.calibration)
        out._check_decoding()
        if config.frozen_graphs != self.config.frozen_graphs:
            out._set_networks()
        out.last_timings = DetectorTimings()
        return out

    # --- stages -----------------------------------------------------------------

    def rgb_proposals(self, frame: Frame) -> Proposals:
        """The proposal network's boxes on ``frame.image`` (none for a blank image)."""
        cfg = self.config
        return self.proposal_net.propose(
            frame.image,
            cfg.proposal_score_threshold,
            cfg.max_proposals,
            self._proposal_heads,
            box_nms_iou=cfg.proposal_box_nms_iou,
        )[0]

    def lidar_proposals(
        self,
        frame: Frame,
        ground: np.ndarray | None = None,
        non_ground: np.ndarray | None = None,
    ) -> Proposals:
        """Image boxes of the car-sized non-ground LiDAR clusters.

        ``ground`` (3,) the frame's road plane and ``non_ground`` (M, 4) its points
        above it (:func:`~detector.model.roi.non_ground_points`), each found here when None.
        """
        if ground is None:
            ground = estimate_ground(frame.points, self.lidar_config)
        if non_ground is None:
            non_ground = non_ground_points(frame.points, self.lidar_config, ground)
        return lidar_proposals(
            non_ground,
            frame.calib,
            frame.image.shape[:2],
            self.lidar_config,
            ground,
            clutter_removed=True,
        )

    def raw(self, frame: Frame, boxes: Proposals | np.ndarray) -> RawOutput:
        """Uncalibrated outputs for given (K, 4) pixel boxes (or ``Proposals``) of a frame.

        Ground removal, a deterministic RoI batch and the network in eval mode
        under ``torch.inference_mode``; K = 0 gives empty arrays.
        """
        image_boxes = boxes.boxes if isinstance(boxes, Proposals) else boxes
        image_boxes = np.asarray(image_boxes, dtype=np.float64).reshape(-1, 4)
        batch = build_roi_batch(
            frame.image,
            non_ground_points(frame.points, self.lidar_config),
            frame.calib,
            image_boxes,
            self.model.config.camera.crop_size_px,
            self.model.config.pointnet.num_points,
            rng=None,
            point_extents=self.model.config.decoder.point_extents,
        )
        return self._network(batch)

    def _network(self, batch: Any) -> RawOutput:
        k = batch.size
        if k == 0:
            empty3 = np.zeros((0, 8, 3))
            return RawOutput(
                np.zeros((0, 7)), empty3, empty3, empty3, np.zeros(0), np.zeros(0), np.zeros(0)
            )
        # eval() walks every submodule (~3 ms a frame): only when someone switched it back.
        if self._mcff.training:
            self._mcff.eval()
        with torch.inference_mode():
            out = self._mcff(batch)
        dec = out.decoder
        return RawOutput(
            boxes=dec.boxes.double().numpy(),
            corners=dec.corners.double().numpy(),
            q_lo=dec.q_lo.double().numpy(),
            q_hi=dec.q_hi.double().numpy(),
            network_score=torch.sigmoid(dec.score_logit).double().numpy(),
            nmi=out.fusion.nmi_raw.double().numpy(),
            point_count=batch.mask.sum(dim=1).double().numpy(),
        )

    def calibrate_bounds(
        self, corners: np.ndarray, q_lo: np.ndarray, q_hi: np.ndarray, nmi: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """(K, 8, 3) raw quantile corners -> finite calibrated bounds (module docstring)."""
        cal = self.calibrator
        if len(corners) == 0 or cal is None:
            lower, upper = q_lo, q_hi
        elif isinstance(cal, MondrianCQR):
            lower, upper = cal.apply(q_lo, q_hi, nmi)
        else:
            lower, upper = cal.apply(q_lo, q_hi)
        return finalise_bounds(corners, lower, upper, self.config.max_half_width_m)

    # --- the whole frame ----------------------------------------------------------

    def detect(self, frame: Frame) -> Detections:
        """``frame`` -> calibrated :class:`Detections` (see the module docstring)."""
        return self.detect_timed(frame).detections

    def detect_timed(self, frame: Frame, proposals: Proposals | None = None) -> TimedDetections:
        """:meth:`detect` with its :class:`DetectorTimings` (also kept in ``last_timings``).

        ``proposals``, when given, replace the configured proposal source (both
        proposal stages then take 0 ms); the benchmark feeds K boxes this way.
        """
        cfg = self.config
        previous_threads = torch.get_num_threads()
        if cfg.num_threads is not None and cfg.num_threads != previous_threads:
            torch.set_num_threads(cfg.num_threads)
        try:
            return self._detect(frame, proposals)
        finally:
            if torch.get_num_threads() != previous_threads:
                torch.set_num_threads(previous_threads)

    def _detect(self, frame: Frame, given: Proposals | None) -> TimedDetections:
        cfg = self.config
        start = _timer()
        t_rgb = t_lidar = 0.0
        rgb: Proposals | None = None
        lidar: Proposals | None = None
        # One road-plane fit and one ground removal per frame, shared by the LiDAR
        # proposals and the frustums (clustering only ever looks above the plane).
        ground = estimate_ground(frame.points, self.lidar_config)
        non_ground = non_ground_points(frame.points, self.lidar_config, ground)
        if given is not None:
            proposals = given
        elif cfg.proposals == "oracle":
            if frame.labels is None:
                raise ValueError(f"frame {frame.frame_id}: oracle proposals need labels")
            proposals = oracle_proposals(frame.labels)
        else:
            t0 = _timer()
            rgb = self.rgb_proposals(frame) if cfg.proposals in ("merged", "rgb") else None
            t1 = _timer()
            lidar = (
                self.lidar_proposals(frame, ground, non_ground)
                if cfg.proposals in ("merged", "lidar")
                else None
            )
            if rgb is not None and lidar is not None:
                proposals = merge_proposals(rgb, lidar, cfg.merge_iou)
            else:
                proposals = rgb if rgb is not None else lidar  # type: ignore[assignment]
                assert proposals is not None
            # The merge is booked to the LiDAR stage: it exists only because of it.
            t_rgb, t_lidar = t1 - t0, _timer() - t1

        clear_range = self.active_clear_range()
        t3 = _timer()
        if len(proposals) == 0:
            per_frame = self._per_frame(frame, rgb, lidar, clear_range)
            end = _timer()
            timings = DetectorTimings(
                proposals_ms=t_rgb,
                lidar_proposals_ms=t_lidar,
                condition_ms=end - t3,
                total_ms=end - start,
            )
            self.last_timings = timings
            return TimedDetections(Detections.empty(**per_frame), timings)
        batch = build_roi_batch(
            frame.image,
            non_ground,
            frame.calib,
            proposals.boxes,
            self.model.config.camera.crop_size_px,
            self.model.config.pointnet.num_points,
            rng=None,
            point_extents=self.model.config.decoder.point_extents,
        )
        t4 = _timer()
        raw = self._network(batch)
        t5 = _timer()

        finite = (
            np.isfinite(raw.boxes).all(axis=1)
            & np.isfinite(raw.q_lo).all(axis=(1, 2))
            & np.isfinite(raw.q_hi).all(axis=(1, 2))
            & np.isfinite(raw.corners).all(axis=(1, 2))
            & np.isfinite(raw.network_score)
            & np.isfinite(raw.nmi)
        )
        w = cfg.proposal_score_weight
        score = raw.network_score ** (1.0 - w) * proposals.scores**w
        threshold = cfg.score_threshold
        if clear_range is not None:
            # Report what the clear range's guarantee was fitted for (module docstring).
            threshold = max(threshold, clear_range.fitted_threshold)
        candidates = np.flatnonzero(finite & (score >= threshold))
        keep = candidates[nms_bev(raw.boxes[candidates], score[candidates], cfg.nms_iou_bev)]
        t6 = _timer()
        lower, upper = self.calibrate_bounds(
            raw.corners[keep], raw.q_lo[keep], raw.q_hi[keep], raw.nmi[keep]
        )
        t7 = _timer()
        per_frame = self._per_frame(frame, rgb, lidar, clear_range)
        t8 = _timer()
        detections = Detections(
            boxes=raw.boxes[keep],
            corners=raw.corners[keep],
            lower=lower,
            upper=upper,
            bbox=proposals.boxes[keep],
            score=score[keep],
            nmi=raw.nmi[keep],
            mau=box_uncertainty(lower, upper),
            **per_frame,
        )
        end = _timer()
        timings = DetectorTimings(
            proposals_ms=t_rgb,
            lidar_proposals_ms=t_lidar,
            roi_ms=t4 - t3,
            network_ms=t5 - t4,
            nms_ms=t6 - t5,
            calibration_ms=t7 - t6,
            condition_ms=t8 - t7,
            total_ms=end - start,
            num_proposals=len(proposals),
            dropped_nonfinite=int((~finite).sum()),
        )
        self.last_timings = timings
        return TimedDetections(detections, timings)

    @staticmethod
    def _per_frame(
        frame: Frame,
        rgb: Proposals | None,
        lidar: Proposals | None,
        clear_range: ClearRangeEntry | None,
    ) -> dict[str, np.ndarray]:
        """The per-frame fields of :class:`Detections`: ``condition`` always, the clear
        range and its corridor edges when ``clear_range`` applies."""
        none = np.zeros((0, 4))
        phi = condition_features(
            frame.points,
            frame.image,
            none if rgb is None else rgb.boxes,
            none if lidar is None else lidar.boxes,
        ).vector
        out = {"condition": phi}
        if clear_range is not None:
            calibrator = clear_range.calibrator
            out["clear_range_m"] = calibrator.predict(phi)
            out["corridor_edges_m"] = np.asarray(calibrator.edges, dtype=np.float64)
        return out


def detect(frame: Frame, detector: MCFFDetector) -> Detections:
    """Functional form of :meth:`MCFFDetector.detect`."""
    return detector.detect(frame)


__all__ = [
    "CALIBRATION_KINDS",
    "CALIBRATOR_CLASSES",
    "PROPOSAL_SOURCES",
    "STAGES",
    "DetectorConfig",
    "MCFFDetector",
    "RawOutput",
    "DetectorTimings",
    "TimedDetections",
    "detect",
    "finalise_bounds",
]
