"""Training of the MCFF detector: proposals, RoI samples, the MCFF loss.

``train(data_dir, out_path, config)`` reads the ``train`` split of a
KITTI-layout folder and, top to bottom:

1. trains the 2D proposal network on the split's images
   (:func:`detector.proposals.proposal_net.train_proposal_net`, ``proposal_epochs``);
2. builds the RoI samples once (:func:`detector.training.roi_samples.build_samples`:
   jittered ground-truth boxes, random negatives and the real proposals of
   the net just trained, merged with the LiDAR proposals);
3. trains :class:`detector.model.mcff_net.MCFFNet` with AdamW (cosine learning-rate
   decay over all steps to ``min_lr_fraction``, gradient-norm clipping): per
   batch, the docs/design.md §3 loss :func:`detector.training.loss.mcff_loss` on the positives
   plus ``score_weight`` times the score head's BCE on every sample, with a
   fresh :class:`detector.training.loss.CoverageTracker` each epoch;
4. after the proposal stage and after every epoch writes the checkpoint
   atomically, and the per-epoch CSV / TensorBoard log beside it
   (:mod:`detector.training.training_log`).

Determinism: on CPU a run repeats bitwise for a ``seed`` and ``num_threads``.
The MCFF weights are initialised from ``seed`` inside a forked torch RNG (the
caller's global RNG state is untouched), the samples from a numpy generator
seeded ``(seed, 1)``, and one ``torch.Generator`` drives shuffling and the
latent samples; its state, the optimiser's and the epoch are checkpointed, so
``resume=True`` after an interruption reaches the same weights as an
uninterrupted run. Deterministic algorithms and the thread count are set only
inside :func:`train` and restored afterwards.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from detector.errors import ConfigError, DataError
from detector.frames import Frame
from detector.io.checkpoint import config_from_dict, load_checkpoint, save_checkpoint
from detector.io.kitti import KittiDataset, frame_paths, read_image, read_labels, read_split
from detector.model.fusion import FusionOutput
from detector.model.mcff_net import MCFFNet, ModelConfig
from detector.proposals.lidar import LidarProposalConfig, lidar_proposals
from detector.proposals.proposal_net import ProposalNet, ProposalNetConfig, train_proposal_net
from detector.proposals.proposal_set import merge_proposals
from detector.training.loss import CoverageTracker, LossConfig, LossOutput, mcff_loss
from detector.training.roi_samples import Proposer, RoiSampleConfig, RoiSamples, build_samples
from detector.training.training_log import (
    LOG_COLUMNS,
    TensorBoardLog,
    log_paths,
    progress_bar,
    write_log,
)

TRAIN_SPLIT = "train"


@dataclass(frozen=True)
class TrainConfig:
    """Everything a training run depends on (stored in the checkpoint as ``"train"``)."""

    epochs: int = 12
    """MCFF training epochs over the RoI samples, in [1, 10000]."""
    batch_size: int = 128
    """Proposals per optimiser step, in [2, 65536]."""
    learning_rate: float = 2e-3
    """Peak AdamW learning rate, in (0, 1]."""
    min_lr_fraction: float = 0.05
    """Final learning rate of the cosine decay over the peak, in [0, 1]."""
    weight_decay: float = 1e-4
    """AdamW weight decay, >= 0."""
    grad_clip_norm: float = 10.0
    """Largest gradient 2-norm per step (the interval score's 2/alpha = 20 slope makes early
    steps steep), > 0."""
    seed: int = 0
    """Root seed of weights, samples, shuffling and latent noise, >= 0."""
    proposal_epochs: int = 10
    """Epochs of the 2D proposal network, in [1, 10000]."""
    score_weight: float = 1.0
    """Weight of the score head's BCE (positives vs negatives), >= 0."""
    num_threads: int = 1
    """Torch CPU threads inside ``train``, in [1, 256] (results repeat only at equal counts).
    One is the default: on a 2-core machine shared with other work, two threads ran the
    small per-sample kernels several times slower (spin-waiting), not faster."""
    tensorboard: bool = True
    """Also write TensorBoard scalars (when the package is installed)."""
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    proposal_net: ProposalNetConfig = field(default_factory=ProposalNetConfig)
    lidar: LidarProposalConfig = field(default_factory=LidarProposalConfig)
    samples: RoiSampleConfig = field(default_factory=RoiSampleConfig)

    def __post_init__(self) -> None:
        integers = {
            "epochs": (1, 10000),
            "batch_size": (2, 65536),
            "proposal_epochs": (1, 10000),
            "num_threads": (1, 256),
            "seed": (0, 2**63 - 1),
        }
        for name, (lo, hi) in integers.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise ConfigError(f"TrainConfig.{name} must be an integer, got {value!r}")
            if not lo <= value <= hi:
                raise ConfigError(f"TrainConfig.{name} must lie in [{lo}, {hi}], got {value}")
        if not 0.0 < self.learning_rate <= 1.0:
            raise ConfigError(
                f"TrainConfig.learning_rate must lie in (0, 1], got {self.learning_rate}"
            )
        if not 0.0 <= self.min_lr_fraction <= 1.0:
            raise ConfigError(
                f"TrainConfig.min_lr_fraction must lie in [0, 1], got {self.min_lr_fraction}"
            )
        for name in ("weight_decay", "score_weight"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"TrainConfig.{name} must be finite and >= 0, got {value}")
        if not (math.isfinite(self.grad_clip_norm) and self.grad_clip_norm > 0):
            raise ConfigError(
                f"TrainConfig.grad_clip_norm must be finite and > 0, got {self.grad_clip_norm}"
            )
        kinds = {
            "model": ModelConfig,
            "loss": LossConfig,
            "proposal_net": ProposalNetConfig,
            "lidar": LidarProposalConfig,
            "samples": RoiSampleConfig,
        }
        for name, kind in kinds.items():
            if not isinstance(getattr(self, name), kind):
                raise ConfigError(
                    f"TrainConfig.{name} must be a {kind.__name__}, "
                    f"got {type(getattr(self, name)).__name__}"
                )


@dataclass(frozen=True)
class TrainSummary:
    """What :func:`train` did: the files it wrote, the epochs this call ran (0 when a
    resumed run had already finished), the last epoch's log row, and the wall time."""

    checkpoint: Path
    log_csv: Path
    epochs_run: int
    final: dict[str, float]
    seconds: float


class DataFolderError(DataError):
    """The data folder is not a KITTI layout with a non-empty, complete train split."""


# --- checks before any work ---------------------------------------------------------


def check_data_dir(data_dir: str | os.PathLike[str], split: str = TRAIN_SPLIT) -> list[str]:
    """The frame ids of ``split``, after checking every file training reads exists.

    Raises :class:`DataFolderError` naming the folder or the first missing file.
    """
    root = Path(data_dir)
    if not root.is_dir():
        raise DataFolderError(f"data folder {root} does not exist or is not a folder")
    if not (root / "training").is_dir():
        raise DataFolderError(f"data folder {root} has no training/ folder (not a KITTI layout)")
    try:
        ids = read_split(root, split)
    except FileNotFoundError as exc:
        raise DataFolderError(
            f"data folder {root} has no ImageSets/{split}.txt (not a KITTI layout)"
        ) from exc
    if not ids:
        raise DataFolderError(f"data folder {root}: the {split} split is empty")
    for frame_id in ids:
        paths = frame_paths(root, frame_id)
        for required in (paths.image, paths.velodyne, paths.calib, paths.label):
            if not required.is_file():
                raise DataFolderError(f"data folder {root}: frame {frame_id} lacks {required}")
    return ids


def check_out_path(out_path: str | os.PathLike[str]) -> Path:
    """Refuse a checkpoint path that is a folder or whose folder cannot be made or written."""
    path = Path(out_path)
    if path.is_dir():
        raise DataError(f"out_path {path} is a folder; give a checkpoint file name")
    parent = path.absolute().parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DataError(f"out_path {path}: cannot create its folder {parent}: {exc}") from exc
    if not os.access(parent, os.W_OK | os.X_OK):
        raise DataError(f"out_path {path}: its folder {parent} is not writable")
    return path


# --- torch settings, scoped to a run -------------------------------------------------


@contextmanager
def _torch_settings(num_threads: int) -> Iterator[None]:
    threads = torch.get_num_threads()
    deterministic = torch.are_deterministic_algorithms_enabled()
    torch.set_num_threads(num_threads)
    torch.use_deterministic_algorithms(True)
    try:
        # Modules draw their default initialisation from the global RNG even when it
        # is overwritten from a seeded generator later: keep the caller's state.
        with torch.random.fork_rng(devices=[]):
            yield
    finally:
        torch.use_deterministic_algorithms(deterministic)
        torch.set_num_threads(threads)


def init_model(config: ModelConfig, seed: int) -> MCFFNet:
    """An MCFFNet initialised from ``seed`` without touching the caller's global RNG."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return MCFFNet(config)


def learning_rate(config: TrainConfig, step: int, total_steps: int) -> float:
    """Cosine decay from ``learning_rate`` at step 0 to ``min_lr_fraction`` of it at the end."""
    progress = min(step / max(total_steps, 1), 1.0)
    floor = config.min_lr_fraction
    return config.learning_rate * (
        floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * progress))
    )


# --- data -------------------------------------------------------------------------


def _proposal_training_pairs(
    root: Path, ids: list[str], config: ProposalNetConfig
) -> list[tuple[np.ndarray, np.ndarray]]:
    pairs = []
    for frame_id in ids:
        # Images and boxes only: the point clouds would multiply the memory for nothing.
        paths = frame_paths(root, frame_id)
        labels = read_labels(paths.label)
        keep = np.isin(labels.type, list(config.classes))
        pairs.append((read_image(paths.image), labels.bbox[keep]))
    return pairs


def make_proposer(net: ProposalNet, lidar: LidarProposalConfig) -> Proposer:
    """Frame -> (K, 4) boxes: the RGB proposals merged with the LiDAR ones (inference's set)."""

    def propose(frame: Frame) -> np.ndarray:
        rgb = net.propose(frame.image)[0]
        hw = (int(frame.image.shape[0]), int(frame.image.shape[1]))
        return merge_proposals(rgb, lidar_proposals(frame.points, frame.calib, hw, lidar)).boxes

    return propose


# --- one epoch ----------------------------------------------------------------------

_TERM_COLUMNS = LossOutput._fields


def _select_fusion(fusion: FusionOutput, index: torch.Tensor) -> FusionOutput:
    return FusionOutput(*(t[index] for t in fusion))


def run_epoch(
    model: MCFFNet,
    optimiser: torch.optim.Optimizer,
    samples: RoiSamples,
    config: TrainConfig,
    generator: torch.Generator,
    first_step: int,
    total_steps: int,
    bar: Any = None,
) -> dict[str, float]:
    """One pass over a fresh permutation of ``samples``; returns the epoch's log row
    (without ``epoch`` and ``seconds``). ``first_step`` is the global step count so far."""
    model.train()
    tracker = CoverageTracker()
    n = len(samples)
    order = torch.randperm(n, generator=generator)
    sums = dict.fromkeys(_TERM_COLUMNS, 0.0)
    loss_batches = 0
    extra = {"objective": 0.0, "score_bce": 0.0, "nmi_raw_mean": 0.0, "fallback_fraction": 0.0}
    batches = 0
    lr = learning_rate(config, first_step, total_steps)
    start = time.perf_counter()
    for step, begin in enumerate(range(0, n, config.batch_size), start=first_step):
        index = order[begin : begin + config.batch_size]
        lr = learning_rate(config, step, total_steps)
        for group in optimiser.param_groups:
            group["lr"] = lr
        # ---- forward
        out = model(samples.batch(index), generator)
        positive = samples.positive[index]
        score_bce = F.binary_cross_entropy_with_logits(
            out.decoder.score_logit, positive.to(out.decoder.score_logit.dtype)
        )
        objective = config.score_weight * score_bce
        if bool(positive.any()):
            dec = out.decoder
            terms = mcff_loss(
                samples.target_corners[index][positive],
                dec.corners[positive],
                dec.q_lo[positive],
                dec.q_hi[positive],
                _select_fusion(out.fusion, positive),
                tracker,
                config.loss,
            )
            objective = objective + terms.total
            for name, value in zip(_TERM_COLUMNS, terms, strict=True):
                sums[name] += float(value.detach())
            extra["nmi_raw_mean"] += float(out.fusion.nmi_raw[positive].detach().mean())
            loss_batches += 1
        if not torch.isfinite(objective):
            raise FloatingPointError(
                f"training loss is not finite at step {step} ({float(objective)}); "
                "lower TrainConfig.learning_rate"
            )
        # ---- backward
        optimiser.zero_grad(set_to_none=True)
        objective.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip_norm)
        optimiser.step()
        # ---- bookkeeping
        extra["objective"] += float(objective.detach())
        extra["score_bce"] += float(score_bce.detach())
        extra["fallback_fraction"] += float(out.fusion.fallback.double().mean())
        batches += 1
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{float(objective.detach()):.3f}")
    elapsed = time.perf_counter() - start
    row = {name: sums[name] / max(loss_batches, 1) for name in _TERM_COLUMNS}
    row["nmi_raw_mean"] = extra["nmi_raw_mean"] / max(loss_batches, 1)
    for name in ("objective", "score_bce", "fallback_fraction"):
        row[name] = extra[name] / max(batches, 1)
    row["learning_rate"] = lr
    row["samples_per_s"] = n / elapsed if elapsed > 0 else math.inf
    return row


# --- the run --------------------------------------------------------------------------


def _package_version() -> str:
    try:
        return metadata.version("mcff-gym")
    except metadata.PackageNotFoundError:
        return "unknown"


def _check_resume_config(saved: dict[str, Any], config: TrainConfig, path: Path) -> None:
    previous = config_from_dict(TrainConfig, saved)
    if dataclasses.replace(previous, epochs=config.epochs) != config:
        differing = [
            f.name
            for f in dataclasses.fields(TrainConfig)
            if f.name != "epochs" and getattr(previous, f.name) != getattr(config, f.name)
        ]
        raise ConfigError(
            f"cannot resume {path}: its TrainConfig differs in {differing} "
            "(only epochs may change on resume)"
        )


def _check_resume_data(meta: dict[str, Any], root: Path, path: Path) -> None:
    """ConfigError naming both folders when ``path`` was trained on another data folder."""
    saved = meta.get("data_dir")
    if saved is None:
        return  # written before the data folder was recorded
    if Path(str(saved)).resolve() != root.resolve():
        raise ConfigError(
            f"cannot resume {path}: it was trained on the data folder {saved}, "
            f"not on {root.absolute()} (--data)"
        )


def train(
    data_dir: str | os.PathLike[str],
    out_path: str | os.PathLike[str],
    config: TrainConfig | None = None,
    resume: bool = False,
    progress: bool = True,
    overwrite: bool = False,
) -> TrainSummary:
    """Train the proposal net and MCFFNet on ``data_dir``'s train split; write ``out_path``.

    See the module docstring for the stages and the determinism contract.
    Without ``resume`` an existing checkpoint at ``out_path`` is refused
    (:class:`DataError`) unless ``overwrite``, which replaces it and its log.
    With ``resume`` the run continues from ``out_path``'s last completed epoch
    (skipping the proposal stage), or starts afresh when the file does not
    exist; its TrainConfig must equal ``config`` except for ``epochs``, and it
    must have been trained on the same ``data_dir``. Raises
    :class:`DataFolderError`, :class:`DataError` or :class:`ConfigError` before
    any work for a bad data folder, an unwritable ``out_path`` or a bad resume.
    """
    config = TrainConfig() if config is None else config
    if not isinstance(config, TrainConfig):
        raise ConfigError(f"config must be a TrainConfig, got {type(config).__name__}")
    began = time.perf_counter()
    root = Path(data_dir)
    ids = check_data_dir(root)
    out = check_out_path(out_path)
    if not resume and not overwrite and out.exists():
        raise DataError(
            f"out_path {out} already exists; pass resume=True (--resume) to continue it "
            "or overwrite=True (--overwrite) to replace it"
        )
    log_csv, tb_dir = log_paths(out)
    state = load_checkpoint(out) if resume and out.is_file() else None
    if state is not None:
        _check_resume_config(state["configs"]["train"], config, out)
        _check_resume_data(state.get("meta", {}), root, out)

    with _torch_settings(config.num_threads):
        # ---- stage 1: the 2D proposal network
        if state is None:
            pairs = _proposal_training_pairs(root, ids, config.proposal_net)
            proposal_net, proposal_history = train_proposal_net(
                pairs,
                config.proposal_net,
                epochs=config.proposal_epochs,
                seed=config.seed,
                progress=progress,
            )
            del pairs
            proposal_history_dict = dataclasses.asdict(proposal_history)
            model = init_model(config.model, config.seed)
            generator = torch.Generator().manual_seed(config.seed)
            history: list[dict[str, float]] = []
        else:
            proposal_net = ProposalNet(config.proposal_net)
            proposal_net.load_state_dict(state["models"]["proposal_net"])
            proposal_net.eval()
            proposal_history_dict = state["training"]["proposal_history"]
            model = MCFFNet(config.model)
            model.load_state_dict(state["models"]["mcff"])
            generator = torch.Generator()
            generator.set_state(state["training"]["torch_rng_state"])
            history = list(state["training"]["history"])
        optimiser = torch.optim.AdamW(
            model.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay
        )
        if state is not None:
            optimiser.load_state_dict(state["training"]["optimizer"])
        start_epoch = len(history)
        if start_epoch >= config.epochs:
            return TrainSummary(
                checkpoint=out,
                log_csv=log_csv,
                epochs_run=0,
                final=dict(history[-1]) if history else {},
                seconds=time.perf_counter() - began,
            )

        meta = {
            "command": " ".join(sys.argv) if sys.argv and sys.argv[0] else "train()",
            "seed": config.seed,
            "data_dir": str(root.absolute()),
            "package_version": _package_version(),
            "train_frames": len(ids),
        }

        def save(epoch: int) -> None:
            save_checkpoint(
                out,
                configs={
                    "model": config.model,
                    "proposal_net": config.proposal_net,
                    "lidar": config.lidar,
                    "loss": config.loss,
                    "train": config,
                },
                models={"mcff": model.state_dict(), "proposal_net": proposal_net.state_dict()},
                training={
                    "epoch": epoch,
                    "optimizer": optimiser.state_dict(),
                    "torch_rng_state": generator.get_state(),
                    "history": history,
                    "proposal_history": proposal_history_dict,
                },
                meta=meta,
            )
            write_log(log_csv, history)

        # The proposal stage is the costly one to repeat: checkpoint it at once.
        if state is None:
            save(0)

        # ---- stage 2: RoI samples, once
        dataset = KittiDataset(root)
        samples = build_samples(
            (dataset.frame(i) for i in ids),
            config.model,
            config.lidar,
            config.samples,
            np.random.default_rng([config.seed, 1]),
            progress=progress,
            proposer=make_proposer(proposal_net, config.lidar),
            total=len(ids),
        )
        meta.update(samples=len(samples), positives=samples.num_positive)

        # ---- stage 3: MCFF epochs
        steps_per_epoch = math.ceil(len(samples) / config.batch_size)
        total_steps = config.epochs * steps_per_epoch
        board = TensorBoardLog(tb_dir, enabled=config.tensorboard)
        bar = progress_bar(total_steps, start_epoch * steps_per_epoch, progress)
        try:
            for epoch in range(start_epoch, config.epochs):
                tic = time.perf_counter()
                row = run_epoch(
                    model,
                    optimiser,
                    samples,
                    config,
                    generator,
                    epoch * steps_per_epoch,
                    total_steps,
                    bar,
                )
                row["epoch"] = epoch + 1
                row["seconds"] = time.perf_counter() - tic
                history.append({c: row[c] for c in LOG_COLUMNS})
                save(epoch + 1)
                board.log_epoch(history[-1])
        finally:
            bar.close()
            board.close()
    return TrainSummary(
        checkpoint=out,
        log_csv=log_csv,
        epochs_run=len(history) - start_epoch,
        final=dict(history[-1]) if history else {},
        seconds=time.perf_counter() - began,
    )
