"""A tiny anchor-free 2D proposal network (CenterNet-style), trained from scratch.

The paper takes its 2D proposals from YOLOv5s, whose weights cannot be
fetched here (docs/design.md §2, "Proposals"); this network replaces it. It
follows CenterNet (Zhou et al. 2019, "Objects as Points"):

- A backbone: a 4 x 4 patch convolution to stride 4, then strided 3 x 3
  convolutions down to stride 32 (so that the centre cell of a near car sees
  all of it), and a top-down path back to the output ``stride`` (4 or 8)
  through 1 x 1 lateral convolutions, added in (a small FPN).
- Heads, at the output stride: a centre heatmap (one class, logits), the box
  size as ``log(size_px / stride)`` (CenterNet regresses raw pixels; the log
  keeps near and far cars on one scale) and the sub-cell centre offset.
- Targets: a Gaussian per box centred on its centre cell, with CenterNet's
  radius for ``min_overlap`` and ``sigma = (2 r + 1) / 6``, peak exactly 1;
  penalty-reduced focal loss on the heatmap (alpha 2, beta 4), L1 on size and
  offset at the centre cells.
- Decoding: 3 x 3 max-pool NMS on the heatmap, top-k peaks above a threshold.

Each image is standardised by its own mean and standard deviation (folded
into the linear stem, so it costs no full-image pass), so a global gain or
contrast change (night, fog) leaves the network's input unchanged; the
photometric augmentation in training (contrast, gain, offset with clipping,
pixel noise, horizontal flips) covers what that does not. A (near) constant
image, such as a camera blackout, yields no proposals rather than noise.

Inference cost at 416 x 128 with the defaults (stride 8): ~12 M
multiply-adds, 42 k parameters; use ``fused()`` (batch norms folded) to run.

Images are (B, 3, H, W) float in [0, 1]; boxes ``left, top, right, bottom``
in pixels of those images.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval
from tqdm.auto import tqdm

from detector.boxes.nms import check_iou_threshold, nms_2d
from detector.errors import ConfigError
from detector.frames import Frame
from detector.proposals.proposal_set import SOURCE_RGB, Proposals


@dataclass(frozen=True)
class ProposalNetConfig:
    """Architecture, targets, loss, augmentation and optimiser of the proposal network."""

    stride: int = 8
    """Output stride of the heads, 4 or 8 pixels."""
    widths: tuple[int, int, int, int] = (16, 24, 32, 48)
    """Channels of the backbone stages at strides 4, 8, 16 and 32 (the head has the
    output stride's)."""
    min_overlap: float = 0.7
    """CenterNet's IoU a box shifted within the Gaussian radius still keeps, in (0, 1)."""
    focal_alpha: float = 2.0
    """Focusing exponent of the heatmap focal loss, > 0."""
    focal_beta: float = 4.0
    """Penalty reduction exponent of the negatives near a centre, >= 0."""
    size_weight: float = 1.0
    """Weight of the L1 loss on log box size, >= 0."""
    offset_weight: float = 1.0
    """Weight of the L1 loss on the centre offset, >= 0."""
    learning_rate: float = 3e-3
    """AdamW learning rate, > 0."""
    weight_decay: float = 1e-4
    """AdamW weight decay, >= 0."""
    batch_size: int = 8
    """Images per training step, >= 1."""
    gain_range: tuple[float, float] = (0.3, 1.3)
    """Range of the random multiplicative brightness (night < 1), > 0."""
    contrast_range: tuple[float, float] = (0.4, 1.2)
    """Range of the random contrast about the image mean (fog < 1), > 0."""
    bias_range: tuple[float, float] = (-0.1, 0.2)
    """Range of the random additive offset (fog > 0), in [-1, 1]."""
    noise_std_max: float = 0.05
    """Largest standard deviation of the added Gaussian pixel noise, in [0, 1]."""
    flip_probability: float = 0.5
    """Probability of a horizontal flip of a training image, in [0, 1]."""
    blank_std: float = 0.01
    """Images with a pixel standard deviation below this get no proposals, in [0, 1)."""
    classes: tuple[str, ...] = ("Car",)
    """Label types trained on when frames are given."""

    def __post_init__(self) -> None:
        # Configs come back from checkpoints and JSON with lists where tuples were.
        if isinstance(self.classes, str):
            raise ConfigError(
                f"ProposalNetConfig.classes must be a tuple of types, got {self.classes!r}"
            )
        for name in ("widths", "gain_range", "contrast_range", "bias_range", "classes"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        if self.stride not in (4, 8):
            raise ConfigError(f"ProposalNetConfig.stride must be 4 or 8, got {self.stride}")
        if len(self.widths) != 4 or any(int(w) < 1 for w in self.widths):
            raise ConfigError(
                f"ProposalNetConfig.widths must be 4 channel counts >= 1, got {self.widths}"
            )
        if not 0.0 < self.min_overlap < 1.0:
            raise ConfigError(
                f"ProposalNetConfig.min_overlap must lie in (0, 1), got {self.min_overlap}"
            )
        if not self.focal_alpha > 0:
            raise ConfigError(f"ProposalNetConfig.focal_alpha must be > 0, got {self.focal_alpha}")
        for name in ("focal_beta", "size_weight", "offset_weight", "weight_decay"):
            if not getattr(self, name) >= 0:
                raise ConfigError(
                    f"ProposalNetConfig.{name} must be >= 0, got {getattr(self, name)}"
                )
        if not self.learning_rate > 0:
            raise ConfigError(
                f"ProposalNetConfig.learning_rate must be > 0, got {self.learning_rate}"
            )
        if self.batch_size < 1:
            raise ConfigError(f"ProposalNetConfig.batch_size must be >= 1, got {self.batch_size}")
        for name in ("gain_range", "contrast_range"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise ConfigError(
                    f"ProposalNetConfig.{name} must be (low, high) with 0 < low <= high, "
                    f"got {(lo, hi)}"
                )
        lo, hi = self.bias_range
        if not -1.0 <= lo <= hi <= 1.0:
            raise ConfigError(
                f"ProposalNetConfig.bias_range must be (low, high) with -1 <= low <= high <= 1, "
                f"got {(lo, hi)}"
            )
        if not 0.0 <= self.noise_std_max <= 1.0:
            raise ConfigError(
                f"ProposalNetConfig.noise_std_max must lie in [0, 1], got {self.noise_std_max}"
            )
        if not 0.0 <= self.flip_probability <= 1.0:
            raise ConfigError(
                f"ProposalNetConfig.flip_probability must lie in [0, 1], "
                f"got {self.flip_probability}"
            )
        if not 0.0 <= self.blank_std < 1.0:
            raise ConfigError(
                f"ProposalNetConfig.blank_std must lie in [0, 1), got {self.blank_std}"
            )
        if not self.classes:
            raise ConfigError("ProposalNetConfig.classes must name at least one label type")


class ProposalHeads(NamedTuple):
    """Raw network outputs at the output stride s, (B, C, ceil(H / s), ceil(W / s)).

    ``heatmap`` (B, 1, ...) centre logits; ``size`` (B, 2, ...) ``log(w / s),
    log(h / s)``; ``offset`` (B, 2, ...) the centre's position inside its cell,
    ``x / s - floor(x / s)`` and the same for y, nominally in [0, 1).
    """

    heatmap: torch.Tensor
    size: torch.Tensor
    offset: torch.Tensor


class ProposalTargets(NamedTuple):
    """Dense training targets on the heads' grid.

    ``heatmap`` (B, 1, h, w) Gaussians in [0, 1], 1 exactly at centre cells;
    ``size`` and ``offset`` (B, 2, h, w) as in ``ProposalHeads``, valid where
    ``mask`` (B, 1, h, w) is 1 (the centre cells).
    """

    heatmap: torch.Tensor
    size: torch.Tensor
    offset: torch.Tensor
    mask: torch.Tensor


class ProposalLoss(NamedTuple):
    """Scalar loss terms; ``total = heatmap + size_weight size + offset_weight offset``."""

    total: torch.Tensor
    heatmap: torch.Tensor
    size: torch.Tensor
    offset: torch.Tensor


@dataclass(frozen=True)
class ProposalTrainingHistory:
    """Per-epoch means of the loss terms of ``train_proposal_net``."""

    total: tuple[float, ...]
    heatmap: tuple[float, ...]
    size: tuple[float, ...]
    offset: tuple[float, ...]


def output_shape(image_hw: tuple[int, int], stride: int) -> tuple[int, int]:
    """Heads' grid for an (H, W) image: each stride-2 convolution rounds up."""
    height, width = image_hw
    return math.ceil(height / stride), math.ceil(width / stride)


def gaussian_radius(height: np.ndarray, width: np.ndarray, min_overlap: float) -> np.ndarray:
    """CenterNet's Gaussian radius (same units as the (N,) box sizes).

    The smallest of the three corner displacements (both inside, both outside,
    one of each) that keep IoU ``min_overlap`` with the box, exactly as
    CenterNet's ``gaussian_radius`` computes them.
    """
    h = np.asarray(height, dtype=np.float64)
    w = np.asarray(width, dtype=np.float64)
    b1 = h + w
    c1 = w * h * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 + np.sqrt(b1**2 - 4 * c1)) / 2
    b2 = 2 * (h + w)
    c2 = (1 - min_overlap) * w * h
    r2 = (b2 + np.sqrt(b2**2 - 16 * c2)) / 2
    a3 = 4 * min_overlap
    b3 = -2 * min_overlap * (h + w)
    c3 = (min_overlap - 1) * w * h
    r3 = (b3 + np.sqrt(b3**2 - 4 * a3 * c3)) / 2
    return np.minimum(np.minimum(r1, r2), r3)


def make_targets(
    bboxes: Sequence[np.ndarray], image_hw: tuple[int, int], config: ProposalNetConfig
) -> ProposalTargets:
    """Per-image (N_i, 4) pixel boxes -> dense ``ProposalTargets`` for (H, W) images.

    Boxes are clipped to the image; degenerate ones (under a pixel wide or
    high) are skipped. Where two centres share a cell, the smaller box's size
    and offset win (it is the harder one to find), and the heatmaps are
    combined by maximum.
    """
    stride = config.stride
    out_h, out_w = output_shape(image_hw, stride)
    batch = len(bboxes)
    heatmap = np.zeros((batch, out_h, out_w), dtype=np.float32)
    size = np.zeros((batch, 2, out_h, out_w), dtype=np.float32)
    offset = np.zeros((batch, 2, out_h, out_w), dtype=np.float32)
    mask = np.zeros((batch, out_h, out_w), dtype=np.float32)
    ys = np.arange(out_h, dtype=np.float64)[:, None]
    xs = np.arange(out_w, dtype=np.float64)[None, :]
    for b, boxes in enumerate(bboxes):
        boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
        boxes = np.clip(boxes, 0.0, [image_hw[1], image_hw[0], image_hw[1], image_hw[0]])
        w = boxes[:, 2] - boxes[:, 0]
        h = boxes[:, 3] - boxes[:, 1]
        boxes, w, h = boxes[(w >= 1) & (h >= 1)], w[(w >= 1) & (h >= 1)], h[(w >= 1) & (h >= 1)]
        if len(boxes) == 0:
            continue
        # Largest first, so that smaller boxes overwrite shared centre cells.
        order = np.argsort(-(w * h), kind="stable")
        boxes, w, h = boxes[order], w[order], h[order]
        centre = 0.5 * (boxes[:, :2] + boxes[:, 2:]) / stride  # (N, 2) x, y in cells
        cell = np.minimum(np.floor(centre).astype(np.int64), [out_w - 1, out_h - 1])
        radius = np.maximum(
            np.floor(gaussian_radius(h / stride, w / stride, config.min_overlap)), 0
        )
        sigma = (2 * radius + 1) / 6
        dy2 = (ys[None] - cell[:, 1, None, None]) ** 2
        dx2 = (xs[None] - cell[:, 0, None, None]) ** 2
        window = (dy2 <= radius[:, None, None] ** 2) & (dx2 <= radius[:, None, None] ** 2)
        gauss = np.exp(-(dx2 + dy2) / (2 * sigma[:, None, None] ** 2)) * window  # (N, h, w)
        heatmap[b] = np.maximum(heatmap[b], gauss.max(axis=0))
        cx, cy = cell[:, 0], cell[:, 1]
        size[b, 0, cy, cx] = np.log(w / stride)
        size[b, 1, cy, cx] = np.log(h / stride)
        offset[b, 0, cy, cx] = centre[:, 0] - cx
        offset[b, 1, cy, cx] = centre[:, 1] - cy
        mask[b, cy, cx] = 1.0
    return ProposalTargets(
        heatmap=torch.from_numpy(heatmap[:, None]),
        size=torch.from_numpy(size),
        offset=torch.from_numpy(offset),
        mask=torch.from_numpy(mask[:, None]),
    )


def _conv(c_in: int, c_out: int, kernel: int, stride: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, kernel, stride=stride, padding=kernel // 2, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
    )


class ProposalNet(nn.Module):
    """CenterNet-style proposal network; see the module docstring.

    ``generator`` seeds the weight initialisation, so that two nets built with
    equally seeded generators are identical without touching torch's global RNG.
    """

    def __init__(
        self, config: ProposalNetConfig | None = None, generator: torch.Generator | None = None
    ) -> None:
        super().__init__()
        self.config = ProposalNetConfig() if config is None else config
        w4, w8, w16, w32 = (int(w) for w in self.config.widths)
        # A 4 x 4 patch convolution as the stem: full-resolution 3 x 3 layers
        # would cost more than the rest of the network together.
        self.stem_conv = nn.Conv2d(3, w4, 4, stride=4, bias=False)
        self.stem_norm: nn.Module = nn.BatchNorm2d(w4)
        self.stage8 = _conv(w4, w8, 3, 2)
        self.stage16 = nn.Sequential(_conv(w8, w16, 3, 2), _conv(w16, w16, 3, 1))
        self.stage32 = _conv(w16, w32, 3, 2)
        self.lateral32 = nn.Conv2d(w32, w16, 1)
        self.lateral16 = nn.Conv2d(w16, w8, 1)
        self.lateral8 = nn.Conv2d(w8, w4, 1) if self.config.stride == 4 else None
        width = w4 if self.config.stride == 4 else w8
        self.head = _conv(width, width, 3, 1)
        self.out = nn.Conv2d(width, 5, 1)  # heatmap, log w, log h, offset x, offset y
        self.reset_parameters(generator)

    def reset_parameters(self, generator: torch.Generator | None = None) -> None:
        for module in self.modules():
            if isinstance(module, nn.Conv2d):
                nn.init.kaiming_normal_(module.weight, nonlinearity="relu", generator=generator)
                if module.bias is not None:
                    nn.init.zeros_(module.bias)
            elif isinstance(module, nn.BatchNorm2d):
                module.reset_parameters()
        # CenterNet's prior: every cell starts as a centre with probability 0.1.
        nn.init.normal_(self.out.weight, std=1e-3, generator=generator)
        bias = self.out.bias
        assert bias is not None
        with torch.no_grad():
            bias.zero_()
            bias[0] = -math.log((1 - 0.1) / 0.1)

    def forward(self, images: torch.Tensor) -> ProposalHeads:
        """(B, 3, H, W) float images in [0, 1] -> ``ProposalHeads`` at the output stride."""
        # Per-image standardisation: invariant to a global gain and contrast.
        # (torch.var_mean is ~40x slower than two means on one CPU thread.)
        mean = images.mean(dim=(1, 2, 3), keepdim=True)
        var = (images * images).mean(dim=(1, 2, 3), keepdim=True) - mean * mean
        scale = var.clamp_min(1e-4).rsqrt()  # (B, 1, 1, 1)
        pad_h, pad_w = -images.shape[2] % 4, -images.shape[3] % 4
        conv = self.stem_conv
        if pad_h or pad_w:
            # Zero is the image mean after standardising; padding keeps the grid at ceil(H / s).
            x = F.pad((images - mean) * scale, (0, pad_w, 0, pad_h))
            c4 = conv(x)
        else:
            # The stem is linear: standardise its (4x smaller) output instead of the image,
            # conv((x - m) s) = s conv(x) - m s sum(W), which saves two full-image passes.
            weight_sum = conv.weight.sum(dim=(1, 2, 3)).view(1, -1, 1, 1)
            c4 = F.conv2d(images, conv.weight, stride=4) * scale - (mean * scale) * weight_sum
            if conv.bias is not None:
                c4 = c4 + conv.bias.view(1, -1, 1, 1)
        c4 = F.relu(self.stem_norm(c4))  # (B, w4, H/4, W/4)
        c8 = self.stage8(c4)
        c16 = self.stage16(c8)
        c32 = self.stage32(c16)
        p = c16 + F.interpolate(self.lateral32(c32), size=c16.shape[-2:])
        p = c8 + F.interpolate(self.lateral16(p), size=c8.shape[-2:])
        if self.lateral8 is not None:
            p = c4 + F.interpolate(self.lateral8(p), size=c4.shape[-2:])
        out = self.out(self.head(p))  # (B, 5, H/s, W/s)
        return ProposalHeads(heatmap=out[:, :1], size=out[:, 1:3], offset=out[:, 3:5])

    def fused(self) -> ProposalNet:
        """An eval-mode copy with every batch norm folded into its convolution.

        Same outputs as ``self.eval()`` up to float rounding, ~10% faster on a
        CPU; for inference only (the copy has no batch norms left to train).
        """
        copy = ProposalNet(self.config)
        copy.load_state_dict(self.state_dict())
        copy.eval()
        assert isinstance(copy.stem_norm, nn.BatchNorm2d)
        copy.stem_conv = fuse_conv_bn_eval(copy.stem_conv, copy.stem_norm)
        copy.stem_norm = nn.Identity()
        for module in copy.modules():
            if isinstance(module, nn.Sequential) and len(module) == 3:
                conv, norm = module[0], module[1]
                if isinstance(conv, nn.Conv2d) and isinstance(norm, nn.BatchNorm2d):
                    module[0] = fuse_conv_bn_eval(conv, norm)
                    module[1] = nn.Identity()
        return copy

    def loss(self, heads: ProposalHeads, targets: ProposalTargets) -> ProposalLoss:
        """CenterNet's loss: penalty-reduced focal loss + L1 size and offset at centres.

        Every term is normalised by the number of centres in the batch (at least 1).
        """
        cfg = self.config
        prob = torch.sigmoid(heads.heatmap).clamp(1e-4, 1 - 1e-4)
        positive = targets.heatmap.eq(1).float()
        num = positive.sum().clamp_min(1.0)
        pos_loss = -torch.log(prob) * (1 - prob) ** cfg.focal_alpha * positive
        neg_loss = (
            -torch.log(1 - prob)
            * prob**cfg.focal_alpha
            * (1 - targets.heatmap) ** cfg.focal_beta
            * (1 - positive)
        )
        heat = (pos_loss.sum() + neg_loss.sum()) / num
        centres = targets.mask.sum().clamp_min(1.0)
        size = (torch.abs(heads.size - targets.size) * targets.mask).sum() / centres
        offset = (torch.abs(heads.offset - targets.offset) * targets.mask).sum() / centres
        total = heat + cfg.size_weight * size + cfg.offset_weight * offset
        return ProposalLoss(total=total, heatmap=heat, size=size, offset=offset)

    def decode(
        self,
        heads: ProposalHeads,
        score_threshold: float = 0.3,
        max_proposals: int = 20,
        image_hw: tuple[int, int] | None = None,
        box_nms_iou: float | None = None,
    ) -> list[Proposals]:
        """Heads -> per-image ``Proposals`` (``SOURCE_RGB``), best score first.

        Peaks are the cells equal to the 3 x 3 maximum of the heatmap
        probabilities (CenterNet's), or, with ``box_nms_iou`` in [0, 1], every
        cell, its decoded box kept unless a higher-scored kept box overlaps it
        at 2D IoU above ``box_nms_iou``: at stride 8 the centres of a near car
        and of a far one just above it in the image are often one cell apart,
        and the 3 x 3 maximum keeps only one of them. The ``max_proposals``
        best above ``score_threshold`` are kept. With ``image_hw`` the boxes
        are clipped to ``[0, W] x [0, H]``.
        """
        if not 0.0 <= score_threshold <= 1.0:
            raise ValueError(f"score_threshold must lie in [0, 1], got {score_threshold}")
        if max_proposals < 1:
            raise ValueError(f"max_proposals must be >= 1, got {max_proposals}")
        if box_nms_iou is not None:
            check_iou_threshold(box_nms_iou)
        stride = self.config.stride
        with torch.inference_mode():
            prob = torch.sigmoid(heads.heatmap[:, 0])  # (B, h, w)
            keep = prob > score_threshold
            if box_nms_iou is None:
                keep &= F.max_pool2d(prob[:, None], 3, stride=1, padding=1)[:, 0] == prob
            # Few cells pass: gather and decode those only (this runs per frame).
            b_idx, cy, cx = torch.nonzero(keep, as_tuple=True)
            score = prob[b_idx, cy, cx].double().numpy()
            size = heads.size[b_idx, :, cy, cx].double().numpy()  # (P, 2)
            offset = heads.offset[b_idx, :, cy, cx].double().numpy()
        b_np, cy_np, cx_np = b_idx.numpy(), cy.numpy(), cx.numpy()
        centre = (np.stack([cx_np, cy_np], axis=1) + offset) * stride
        half = 0.5 * np.exp(size) * stride
        boxes = np.concatenate([centre - half, centre + half], axis=1)
        if image_hw is not None:
            limits = [image_hw[1], image_hw[0], image_hw[1], image_hw[0]]
            boxes = np.clip(boxes, 0.0, np.asarray(limits, dtype=np.float64))
        out = []
        for b in range(prob.shape[0]):
            rows = np.flatnonzero(b_np == b)
            if box_nms_iou is None:
                rows = rows[np.argsort(-score[rows], kind="stable")]
            else:
                rows = rows[nms_2d(boxes[rows], score[rows], box_nms_iou)]
            rows = rows[:max_proposals]
            out.append(
                Proposals(
                    boxes=boxes[rows],
                    scores=score[rows],
                    source=np.full(len(rows), SOURCE_RGB, dtype=np.int8),
                )
            )
        return out

    def propose(
        self,
        images: np.ndarray,
        score_threshold: float = 0.3,
        max_proposals: int = 20,
        network: Callable[[torch.Tensor], ProposalHeads] | None = None,
        box_nms_iou: float | None = None,
    ) -> list[Proposals]:
        """(B, H, W, 3) or (H, W, 3) uint8 RGB images -> per-image RGB proposals (eval mode).

        Images whose pixel standard deviation is below ``config.blank_std``
        (a blacked-out or frozen-grey camera) get none. ``network`` runs in place
        of this net's forward (the detector passes its frozen graphs of it,
        :class:`~detector.model.frozen.FrozenProposalHeads`); ``box_nms_iou`` as
        for :meth:`decode`.
        """
        array = np.asarray(images)
        if array.ndim == 3:
            array = array[None]
        if array.ndim != 4 or array.shape[3] != 3 or array.dtype != np.uint8:
            raise ValueError(f"images must be (B, H, W, 3) uint8, got {array.shape} {array.dtype}")
        was_training = self.training
        if was_training:
            self.eval()
        with torch.inference_mode():
            # Contiguous NCHW: a permuted view would run every convolution channels-last.
            x = torch.from_numpy(np.ascontiguousarray(array.transpose(0, 3, 1, 2)))
            x = x.float().div_(255.0)
            heads = self(x) if network is None else network(x)
            flat = x.flatten(1)
            mean = flat.mean(dim=1)
            std = ((flat * flat).mean(dim=1) - mean * mean).clamp_min(0.0).sqrt()
        if was_training:
            self.train()
        hw = (int(array.shape[1]), int(array.shape[2]))
        out = self.decode(heads, score_threshold, max_proposals, hw, box_nms_iou)
        blank = std.numpy() < self.config.blank_std
        return [Proposals.empty() if blank[b] else p for b, p in enumerate(out)]


def _training_arrays(
    data: Sequence[Frame] | Sequence[tuple[np.ndarray, np.ndarray]], config: ProposalNetConfig
) -> tuple[torch.Tensor, list[np.ndarray]]:
    images, boxes = [], []
    for item in data:
        if isinstance(item, Frame):
            if item.labels is None:
                raise ValueError(f"frame {item.frame_id} has no labels to train on")
            keep = np.isin(item.labels.type, list(config.classes))
            images.append(item.image)
            boxes.append(item.labels.bbox[keep])
        else:
            image, bbox = item
            images.append(np.asarray(image))
            boxes.append(np.asarray(bbox, dtype=np.float64).reshape(-1, 4))
    if not images:
        raise ValueError("train_proposal_net needs at least one image")
    shapes = {im.shape for im in images}
    if len(shapes) != 1:
        raise ValueError(f"training images must share one shape, got {sorted(shapes)}")
    stack = np.stack(images)
    if stack.ndim != 4 or stack.shape[3] != 3 or stack.dtype != np.uint8:
        raise ValueError(f"training images must be (H, W, 3) uint8, got {stack.shape[1:]}")
    return torch.from_numpy(stack).permute(0, 3, 1, 2).contiguous(), boxes


def _uniform(
    shape: tuple[int, ...], bounds: tuple[float, float], generator: torch.Generator
) -> torch.Tensor:
    lo, hi = bounds
    return lo + (hi - lo) * torch.rand(shape, generator=generator)


def augment(
    images: torch.Tensor,
    boxes: list[np.ndarray],
    config: ProposalNetConfig,
    generator: torch.Generator,
) -> tuple[torch.Tensor, list[np.ndarray]]:
    """Random photometric changes and horizontal flips of a (B, 3, H, W) batch in [0, 1].

    Per image: contrast about its mean, gain, offset and Gaussian noise (a
    night, fog or sensor-noise look), then a flip with its (N_i, 4) boxes.
    """
    batch, _, _, width = images.shape
    shape = (batch, 1, 1, 1)
    mean = images.mean(dim=(1, 2, 3), keepdim=True)
    contrast = _uniform(shape, config.contrast_range, generator)
    gain = _uniform(shape, config.gain_range, generator)
    bias = _uniform(shape, config.bias_range, generator)
    noise_std = _uniform(shape, (0.0, config.noise_std_max), generator)
    noise = torch.randn(images.shape, generator=generator) * noise_std
    out = (((images - mean) * contrast + mean) * gain + bias + noise).clamp(0.0, 1.0)
    flip = torch.rand(batch, generator=generator) < config.flip_probability
    out[flip] = out[flip].flip(-1)
    flipped = []
    for b, bbox in enumerate(boxes):
        if bool(flip[b]):
            bbox = np.stack([width - bbox[:, 2], bbox[:, 1], width - bbox[:, 0], bbox[:, 3]], 1)
        flipped.append(bbox)
    return out, flipped


def train_proposal_net(
    data: Sequence[Frame] | Sequence[tuple[np.ndarray, np.ndarray]],
    config: ProposalNetConfig | None = None,
    epochs: int = 10,
    seed: int = 0,
    progress: bool = True,
    augmentation: bool = True,
) -> tuple[ProposalNet, ProposalTrainingHistory]:
    """Train a ``ProposalNet`` from scratch on frames or ``(image, boxes)`` pairs.

    ``data``: labelled ``Frame`` objects (boxes of ``config.classes``) or pairs
    of an (H, W, 3) uint8 image and its (N, 4) pixel boxes; all images of one
    shape. AdamW with a cosine learning-rate decay over ``epochs``; one
    ``torch.Generator`` seeded with ``seed`` drives initialisation, shuffling
    and augmentation, and deterministic algorithms are enforced inside, so a
    run on CPU repeats exactly for a seed. Returns the model in eval mode and
    the per-epoch mean loss terms.
    """
    config = ProposalNetConfig() if config is None else config
    if epochs < 1:
        raise ValueError(f"epochs must be >= 1, got {epochs}")
    images_u8, boxes = _training_arrays(data, config)
    image_hw = (int(images_u8.shape[2]), int(images_u8.shape[3]))
    generator = torch.Generator().manual_seed(seed)
    previous = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True)
    try:
        model = ProposalNet(config, generator=generator)
        optimiser = torch.optim.AdamW(
            model.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay
        )
        steps_per_epoch = math.ceil(len(boxes) / config.batch_size)
        schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, epochs * steps_per_epoch)
        history: dict[str, list[float]] = {k: [] for k in ProposalLoss._fields}
        epoch_iter = tqdm(range(epochs), desc="proposal net", unit="epoch", disable=not progress)
        model.train()
        for _ in epoch_iter:
            # ---- one epoch over a fresh permutation
            sums = dict.fromkeys(ProposalLoss._fields, 0.0)
            order = torch.randperm(len(boxes), generator=generator)
            for start in range(0, len(boxes), config.batch_size):
                index = order[start : start + config.batch_size]
                batch = images_u8[index].float().div_(255.0)
                batch_boxes = [boxes[int(i)] for i in index]
                if augmentation:
                    batch, batch_boxes = augment(batch, batch_boxes, config, generator)
                targets = make_targets(batch_boxes, image_hw, config)
                terms = model.loss(model(batch), targets)
                optimiser.zero_grad(set_to_none=True)
                terms.total.backward()
                optimiser.step()
                schedule.step()
                for name, value in zip(ProposalLoss._fields, terms, strict=True):
                    sums[name] += float(value.detach()) * len(index)
            for name in ProposalLoss._fields:
                history[name].append(sums[name] / len(boxes))
            epoch_iter.set_postfix(loss=f"{history['total'][-1]:.3f}")
    finally:
        torch.use_deterministic_algorithms(previous)
    model.eval()
    return model, ProposalTrainingHistory(**{k: tuple(v) for k, v in history.items()})
