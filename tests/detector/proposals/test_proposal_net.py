"""The CenterNet-style proposal network: targets, decoding, invariances, a tiny overfit."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from detector.boxes.iou import iou_2d
from detector.frames import Calibration, Frame, ObjectLabels
from detector.proposals.proposal_net import (
    ProposalHeads,
    ProposalNet,
    ProposalNetConfig,
    augment,
    gaussian_radius,
    make_targets,
    output_shape,
    train_proposal_net,
)
from detector.proposals.proposal_set import SOURCE_RGB

IMAGE_HW = (64, 192)


@pytest.fixture(autouse=True)
def one_torch_thread():
    """Training on a shared two-core machine: one thread avoids OpenMP spin contention."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def synthetic_image(rng: np.random.Generator, n_boxes: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Saturated rectangles (whole pixels, disjoint) on a smooth gradient background."""
    height, width = IMAGE_HW
    yy, xx = np.mgrid[0:height, 0:width]
    image = np.stack([xx / width * 120 + 40, yy / height * 100 + 60, np.full(xx.shape, 90.0)], -1)
    boxes: list[np.ndarray] = []
    while len(boxes) < n_boxes:
        w, h = np.round(rng.uniform(24, 56)), np.round(rng.uniform(16, 36))
        left, top = np.round(rng.uniform(0, width - w)), np.round(rng.uniform(0, height - h))
        box = np.array([left, top, left + w, top + h])
        if boxes and iou_2d(box[None], np.array(boxes)).max() > 0:
            continue
        boxes.append(box)
    for box, colour in zip(boxes, [(220, 30, 30), (30, 30, 220), (30, 200, 30)], strict=False):
        left, top, right, bottom = box.astype(int)
        image[top:bottom, left:right] = colour
    return image.astype(np.uint8), np.array(boxes)


def perfect_heads(targets) -> ProposalHeads:
    return ProposalHeads(
        heatmap=torch.logit(targets.heatmap.double(), eps=1e-12),
        size=targets.size.double(),
        offset=targets.offset.double(),
    )


@pytest.mark.parametrize("stride", [4, 8])
def test_heatmap_targets_peak_at_the_box_centres(stride: int) -> None:
    config = ProposalNetConfig(stride=stride)
    boxes = np.array([[10.0, 8.0, 60.0, 40.0], [100.0, 20.0, 130.0, 50.0]])
    targets = make_targets([boxes], IMAGE_HW, config)
    heat = targets.heatmap[0, 0].numpy()
    assert heat.shape == output_shape(IMAGE_HW, stride)
    centre = 0.5 * (boxes[:, :2] + boxes[:, 2:]) / stride
    cx, cy = np.floor(centre).astype(int).T
    np.testing.assert_array_equal(heat[cy, cx], 1.0)
    assert (heat == 1.0).sum() == 2
    assert heat.min() >= 0.0 and heat.max() <= 1.0
    # A Gaussian falls off from its peak, CenterNet's sigma = (2 r + 1) / 6.
    radius = np.floor(gaussian_radius(np.array([32.0]) / stride, np.array([50.0]) / stride, 0.7))
    sigma = (2 * radius[0] + 1) / 6
    if radius[0] >= 1:
        assert heat[cy[0], cx[0] + 1] == pytest.approx(np.exp(-1 / (2 * sigma**2)), rel=1e-5)
    mask = targets.mask[0, 0].numpy()
    np.testing.assert_array_equal(np.argwhere(mask == 1), np.argwhere(heat == 1))


def test_gaussian_radius_grows_with_the_box_and_shrinks_with_the_overlap() -> None:
    small, large = gaussian_radius(np.array([10.0, 40.0]), np.array([20.0, 80.0]), 0.7)
    assert 0 < small < large
    # Scale equivariance: the radius is a length.
    np.testing.assert_allclose(large, 4 * small)
    assert gaussian_radius(np.array([40.0]), np.array([80.0]), 0.9)[0] < large


@pytest.mark.parametrize("stride", [4, 8])
def test_decode_inverts_make_targets(stride: int) -> None:
    model = ProposalNet(ProposalNetConfig(stride=stride))
    rng = np.random.default_rng(0)
    bboxes = [synthetic_image(rng)[1] for _ in range(3)] + [np.zeros((0, 4))]
    targets = make_targets(bboxes, IMAGE_HW, model.config)
    decoded = model.decode(perfect_heads(targets), score_threshold=0.99, max_proposals=10)
    assert len(decoded) == len(bboxes)
    for boxes, proposals in zip(bboxes, decoded, strict=True):
        assert len(proposals) == len(boxes)
        assert np.all(proposals.source == SOURCE_RGB)
        np.testing.assert_allclose(proposals.scores, 1.0, atol=1e-6)
        if len(boxes):
            order = np.argmin(np.abs(proposals.boxes[:, None] - boxes[None]).sum(-1), axis=0)
            np.testing.assert_allclose(proposals.boxes[order], boxes, atol=1e-4)


def test_decode_respects_threshold_and_max_proposals() -> None:
    model = ProposalNet(ProposalNetConfig(stride=8))
    boxes = np.array([[8 * i, 8.0, 8 * i + 7.0, 30.0] for i in range(0, 24, 3)])  # 8 boxes
    heads = perfect_heads(make_targets([boxes], IMAGE_HW, model.config))
    assert len(model.decode(heads, score_threshold=0.5, max_proposals=3)[0]) == 3
    assert len(model.decode(heads, score_threshold=0.5, max_proposals=50)[0]) == 8
    with pytest.raises(ValueError, match="score_threshold"):
        model.decode(heads, score_threshold=1.5)
    with pytest.raises(ValueError, match="max_proposals"):
        model.decode(heads, max_proposals=0)


def stacked_cars_heads(stride: int = 8) -> tuple[ProposalHeads, np.ndarray]:
    """The heads of a near car and a far one just above it, centres one cell apart
    (the far car's score the higher), and a second, weaker cell of the near car's
    box: what the shipped net gives for a car ahead in the ego's lane."""
    grid = output_shape((128, 416), stride)
    heatmap = torch.full((1, 1, *grid), -20.0, dtype=torch.float64)
    size = torch.zeros((1, 2, *grid), dtype=torch.float64)
    offset = torch.full((1, 2, *grid), 0.5, dtype=torch.float64)
    boxes = np.array([[196.0, 64.0, 216.0, 82.0], [210.0, 64.0, 214.0, 68.0]])  # near, far
    cells = [(9, 25), (8, 26)]  # (row, col) of each centre at stride 8: diagonal neighbours
    for (row, col), box, logit in zip(cells, boxes, (0.5, 2.0), strict=True):
        w, h = box[2] - box[0], box[3] - box[1]
        heatmap[0, 0, row, col] = logit
        size[0, :, row, col] = torch.tensor([np.log(w / stride), np.log(h / stride)])
        offset[0, :, row, col] = torch.tensor(
            [(box[0] + box[2]) / 2 / stride - col, (box[1] + box[3]) / 2 / stride - row]
        )
    # The near car's box again from the neighbouring cell, a little shifted and weaker.
    heatmap[0, 0, 9, 24] = 0.0
    size[0, :, 9, 24] = size[0, :, 9, 25]
    offset[0, :, 9, 24] = offset[0, :, 9, 25] + torch.tensor([0.9, 0.0], dtype=torch.float64)
    return ProposalHeads(heatmap, size, offset), boxes


def test_box_nms_keeps_a_near_car_whose_centre_cell_neighbours_a_far_cars() -> None:
    model = ProposalNet(ProposalNetConfig(stride=8))
    heads, boxes = stacked_cars_heads()
    # CenterNet's 3 x 3 maximum: the far car's peak suppresses the near car's cell.
    (peaks,) = model.decode(heads, score_threshold=0.3)
    np.testing.assert_allclose(peaks.boxes, boxes[1:], atol=1e-9)
    # Box NMS: both cars, best score first; the near car's weaker duplicate cell
    # (its box 0.8 px to the left: IoU 0.92) is suppressed.
    (kept,) = model.decode(heads, score_threshold=0.3, box_nms_iou=0.5)
    np.testing.assert_allclose(kept.boxes, boxes[::-1], atol=1e-9)
    assert kept.scores[0] > kept.scores[1] > 0.3
    # An IoU threshold above the duplicate's overlap keeps it too.
    (loose,) = model.decode(heads, score_threshold=0.3, box_nms_iou=0.95)
    assert len(loose) == 3
    duplicate = loose.boxes[2:]
    assert iou_2d(duplicate, boxes[:1])[0, 0] == pytest.approx(19.2 / 20.8, rel=1e-9)
    with pytest.raises(ValueError, match="iou_threshold"):
        model.decode(heads, box_nms_iou=1.5)


@pytest.mark.parametrize(("stride", "hw"), [(8, (128, 416)), (4, (61, 99)), (8, (61, 99))])
def test_heads_live_on_the_output_grid(stride: int, hw: tuple[int, int]) -> None:
    model = ProposalNet(ProposalNetConfig(stride=stride)).eval()
    with torch.no_grad():
        heads = model(torch.rand(2, 3, *hw))
    grid = output_shape(hw, stride)
    assert heads.heatmap.shape == (2, 1, *grid)
    assert heads.size.shape == heads.offset.shape == (2, 2, *grid)


def test_output_is_invariant_to_global_gain_and_contrast() -> None:
    model = ProposalNet(ProposalNetConfig(), torch.Generator().manual_seed(1)).eval()
    images = torch.rand(2, 3, *IMAGE_HW, generator=torch.Generator().manual_seed(2)) * 0.5 + 0.2
    with torch.no_grad():
        reference = model(images)
        dimmed = model(0.4 * images + 0.05)  # a night / fog look, no clipping
    for a, b in zip(reference, dimmed, strict=True):
        torch.testing.assert_close(a, b, atol=2e-4, rtol=1e-4)


def test_stem_standardises_the_image_it_convolves() -> None:
    model = ProposalNet(ProposalNetConfig(), torch.Generator().manual_seed(6)).eval()
    images = torch.rand(2, 3, *IMAGE_HW, generator=torch.Generator().manual_seed(7))
    captured: list[torch.Tensor] = []
    model.stem_norm.register_forward_hook(lambda module, args, out: captured.append(args[0]))
    with torch.no_grad():
        model(images)
        mean = images.mean(dim=(1, 2, 3), keepdim=True)
        std = images.std(dim=(1, 2, 3), keepdim=True, unbiased=False)
        expected = model.stem_conv((images - mean) / std)
    torch.testing.assert_close(captured[0], expected, atol=1e-4, rtol=1e-4)


def test_fused_model_matches_the_eval_model() -> None:
    model = ProposalNet(ProposalNetConfig(), torch.Generator().manual_seed(3))
    # Non-trivial running statistics, so that folding them in is actually exercised.
    model.train()
    with torch.no_grad():
        model(torch.rand(4, 3, *IMAGE_HW, generator=torch.Generator().manual_seed(4)))
    model.eval()
    fused = model.fused()
    images = torch.rand(2, 3, *IMAGE_HW, generator=torch.Generator().manual_seed(5))
    with torch.no_grad():
        for a, b in zip(model(images), fused(images), strict=True):
            torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in fused.modules())


def test_blank_camera_gives_no_proposals() -> None:
    model = ProposalNet(ProposalNetConfig())
    for value in (0, 128):
        blank = np.full((2, *IMAGE_HW, 3), value, dtype=np.uint8)
        out = model.propose(blank, score_threshold=0.0)
        assert [len(p) for p in out] == [0, 0]
    # A real image is not blank: with a zero threshold proposals do come out.
    image, _ = synthetic_image(np.random.default_rng(0))
    assert len(model.propose(image, score_threshold=0.0)[0]) > 0


def test_flip_augmentation_mirrors_image_and_boxes() -> None:
    identity = ProposalNetConfig(
        gain_range=(1.0, 1.0),
        contrast_range=(1.0, 1.0),
        bias_range=(0.0, 0.0),
        noise_std_max=0.0,
        flip_probability=1.0,
    )
    image, boxes = synthetic_image(np.random.default_rng(0))
    batch = torch.from_numpy(image).permute(2, 0, 1)[None].float() / 255
    out, out_boxes = augment(batch, [boxes], identity, torch.Generator().manual_seed(0))
    torch.testing.assert_close(out, batch.flip(-1))
    width = IMAGE_HW[1]
    expected = np.c_[width - boxes[:, 2], boxes[:, 1], width - boxes[:, 0], boxes[:, 3]]
    np.testing.assert_array_equal(out_boxes[0], expected)
    # The mirrored image's coloured pixels lie inside the mirrored boxes.
    left, top, right, bottom = expected[0].astype(int)
    np.testing.assert_allclose(out[0, :, top:bottom, left:right].amax(), 220 / 255, atol=1e-6)


def test_augmentation_stays_in_range_and_depends_on_the_generator() -> None:
    config = ProposalNetConfig()
    batch = torch.rand(4, 3, *IMAGE_HW, generator=torch.Generator().manual_seed(0))
    a, _ = augment(batch, [np.zeros((0, 4))] * 4, config, torch.Generator().manual_seed(1))
    b, _ = augment(batch, [np.zeros((0, 4))] * 4, config, torch.Generator().manual_seed(1))
    c, _ = augment(batch, [np.zeros((0, 4))] * 4, config, torch.Generator().manual_seed(2))
    assert a.min() >= 0 and a.max() <= 1
    torch.testing.assert_close(a, b)
    assert not torch.equal(a, c)


def test_training_is_deterministic_for_a_seed() -> None:
    rng = np.random.default_rng(0)
    data = [synthetic_image(rng) for _ in range(3)]
    config = ProposalNetConfig(batch_size=2)
    first, h1 = train_proposal_net(data, config, epochs=2, seed=7, progress=False)
    second, h2 = train_proposal_net(data, config, epochs=2, seed=7, progress=False)
    other, h3 = train_proposal_net(data, config, epochs=2, seed=8, progress=False)
    assert h1 == h2 and h1 != h3
    for p, q in zip(first.state_dict().values(), second.state_dict().values(), strict=True):
        assert torch.equal(p, q)
    assert not torch.are_deterministic_algorithms_enabled()


def test_tiny_overfit_drives_the_loss_down_and_recovers_the_boxes() -> None:
    rng = np.random.default_rng(0)
    data = [synthetic_image(rng) for _ in range(6)]
    config = ProposalNetConfig(batch_size=6, learning_rate=1e-2)
    model, history = train_proposal_net(
        data, config, epochs=80, seed=0, progress=False, augmentation=False
    )
    assert len(history.total) == 80
    assert history.total[-1] < 0.1 * history.total[0]
    assert history.heatmap[-1] < history.heatmap[0]
    assert history.size[-1] < history.size[0]
    images = np.stack([image for image, _ in data])
    for (_, boxes), proposals in zip(data, model.propose(images, score_threshold=0.3), strict=True):
        assert len(proposals) == len(boxes)
        assert iou_2d(boxes, proposals.boxes).max(axis=1).min() > 0.5


def test_augmented_training_generalises_to_unseen_night_and_fog_images() -> None:
    rng = np.random.default_rng(0)
    train = [synthetic_image(rng) for _ in range(16)]
    test = [synthetic_image(rng) for _ in range(8)]
    config = ProposalNetConfig(batch_size=8, learning_rate=1e-2)
    model, _ = train_proposal_net(train, config, epochs=45, seed=0, progress=False)
    looks = {
        "clear": lambda im: im,
        "night": lambda im: im * 0.25,
        "fog": lambda im: im * 0.4 + 140,
        "noisy night": lambda im: im * 0.3 + rng.normal(0, 6, im.shape),
    }
    for name, look in looks.items():
        images = np.stack([np.clip(look(im.astype(float)), 0, 255) for im, _ in test])
        found = [
            iou_2d(boxes, p.boxes).max(axis=1) > 0.5 if len(p) else np.zeros(len(boxes), bool)
            for (_, boxes), p in zip(test, model.propose(images.astype(np.uint8)), strict=True)
        ]
        assert np.concatenate(found).mean() >= 0.9, name


def test_training_on_frames_uses_the_configured_classes() -> None:
    image, boxes = synthetic_image(np.random.default_rng(0))
    labels = ObjectLabels(
        type=np.array(["Car", "DontCare"]),
        truncated=np.zeros(2),
        occluded=np.zeros(2, dtype=np.int64),
        alpha=np.zeros(2),
        bbox=boxes,
        dimensions=np.ones((2, 3)),
        location=np.ones((2, 3)),
        rotation_y=np.zeros(2),
    )
    calib = Calibration(P2=np.eye(3, 4), R0_rect=np.eye(3), Tr_velo_to_cam=np.eye(3, 4))
    frame = Frame("000000", image, np.zeros((0, 4), np.float32), calib, labels)
    _, history = train_proposal_net([frame], ProposalNetConfig(), epochs=1, progress=False)
    assert len(history.total) == 1 and np.isfinite(history.total[0])
    unlabelled = Frame("000001", image, np.zeros((0, 4), np.float32), calib)
    with pytest.raises(ValueError, match="000001"):
        train_proposal_net([unlabelled], ProposalNetConfig(), epochs=1, progress=False)


def test_training_rejects_mixed_image_shapes() -> None:
    a, boxes = synthetic_image(np.random.default_rng(0))
    with pytest.raises(ValueError, match="shape"):
        train_proposal_net([(a, boxes), (a[:32], boxes)], epochs=1, progress=False)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("stride", 16),
        ("widths", (8, 8, 8)),
        ("min_overlap", 1.0),
        ("focal_alpha", 0.0),
        ("learning_rate", 0.0),
        ("batch_size", 0),
        ("gain_range", (0.0, 1.0)),
        ("contrast_range", (1.2, 0.4)),
        ("bias_range", (-2.0, 0.0)),
        ("noise_std_max", -0.1),
        ("flip_probability", 1.5),
        ("blank_std", 1.0),
        ("classes", ()),
    ],
)
def test_bad_config_raises_naming_the_field(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        ProposalNetConfig(**{field: value})  # type: ignore[arg-type]
