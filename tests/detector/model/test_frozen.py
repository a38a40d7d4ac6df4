"""Frozen TorchScript graphs: bit-identical to the eager networks, or refused."""

from __future__ import annotations

import dataclasses
import pickle

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import nn

from detector.bench import synthetic_frame
from detector.detect import DetectorConfig, MCFFDetector
from detector.model import frozen as frozen_module
from detector.model.camera_encoder import CameraEncoderConfig
from detector.model.frozen import (
    GRAPH_CACHE_SIZE,
    FreezeError,
    FrozenBranch,
    FrozenProposalHeads,
    cache_size,
    cached,
    clear_cache,
    freeze,
    state_digest,
    torch_threads,
)
from detector.model.fusion import GaussianLatent
from detector.model.mcff_net import MCFFNet, ModelConfig
from detector.model.pointnet import PointNetConfig
from detector.model.roi import RoiBatch
from detector.proposals.proposal_net import ProposalHeads, ProposalNet, ProposalNetConfig

SMALL = ModelConfig(
    camera=CameraEncoderConfig(crop_size_px=32, width_multiplier=0.25, last_channels=64),
    pointnet=PointNetConfig(num_points=64, mlp_channels=(16, 32), head_channels=(32,)),
)


def _net(modalities: str = "fusion") -> MCFFNet:
    torch.manual_seed(0)  # a test is an entry point: module initialisation uses the global RNG
    return MCFFNet(dataclasses.replace(SMALL, modalities=modalities)).eval()  # type: ignore[arg-type]


NETS = {m: _net(m) for m in ("fusion", "camera", "lidar")}
FROZEN = {m: net.frozen() for m, net in NETS.items()}


def _batch(size: int, valid: float, seed: int) -> RoiBatch:
    gen = torch.Generator().manual_seed(seed)
    n = SMALL.pointnet.num_points
    mask = torch.rand(size, n, generator=gen) < valid
    return RoiBatch(
        crops=torch.rand(size, 3, 32, 32, generator=gen),
        points=torch.randn(size, n, 4, generator=gen),
        mask=mask,
        geometry=torch.randn(size, 9, generator=gen),
        centroid=torch.randn(size, 3, generator=gen),
        angle=torch.randn(size, generator=gen),
    )


def _tensors(output) -> list[torch.Tensor]:
    if isinstance(output, torch.Tensor):
        return [output]
    return [t for item in output for t in _tensors(item)]


@settings(max_examples=15, deadline=None)
@given(
    size=st.integers(1, 17),
    valid=st.sampled_from([0.0, 0.05, 0.5, 1.0]),
    seed=st.integers(0, 2**16),
    modalities=st.sampled_from(["fusion", "camera", "lidar"]),
)
def test_frozen_mcff_net_is_bit_identical_to_the_eager_one(size, valid, seed, modalities):
    # Any batch size (the graphs were traced on two objects), empty frustums included.
    batch = _batch(size, valid, seed)
    with torch.inference_mode():
        eager = _tensors(NETS[modalities](batch))
        frozen = _tensors(FROZEN[modalities](batch))
    assert len(eager) == len(frozen)
    for a, b in zip(eager, frozen, strict=True):
        assert torch.equal(a, b)


def test_frozen_copy_replaces_only_the_used_branches():
    assert isinstance(FROZEN["fusion"].camera, FrozenBranch)
    assert isinstance(FROZEN["fusion"].lidar, FrozenBranch)
    assert isinstance(FROZEN["fusion"].decoder, FrozenBranch)
    assert not isinstance(FROZEN["camera"].lidar, FrozenBranch)
    assert not isinstance(FROZEN["lidar"].camera, FrozenBranch)
    # The original keeps its eager modules and its training flag.
    net = _net().train()
    net.frozen()
    assert net.training and not isinstance(net.camera, FrozenBranch)


def test_frozen_proposal_heads_trace_one_graph_per_shape_and_match_eager():
    net = ProposalNet(ProposalNetConfig(widths=(8, 8, 16, 16)), torch.Generator().manual_seed(0))
    net = net.fused()
    heads = FrozenProposalHeads(net, ProposalHeads)
    rng = np.random.default_rng(0)
    # 64 x 96 needs no padding; 62 x 90 takes the padded branch, which a single
    # trace of the other size would have baked out.
    for hw in ((64, 96), (62, 90), (64, 96)):
        image = rng.integers(0, 256, size=(*hw, 3), dtype=np.uint8)
        with torch.inference_mode():
            x = torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1)))[None].float()
            eager, frozen = net(x / 255.0), heads(x / 255.0)
        assert isinstance(frozen, ProposalHeads)
        for a, b in zip(eager, frozen, strict=True):
            assert torch.equal(a, b)
        plain = net.propose(image, 0.0, 50)[0]
        via_graph = net.propose(image, 0.0, 50, network=heads)[0]
        np.testing.assert_array_equal(plain.boxes, via_graph.boxes)
        np.testing.assert_array_equal(plain.scores, via_graph.scores)
    assert sorted(heads.graphs) == [(1, 3, 62, 90), (1, 3, 64, 96)]


class _Counter(nn.Module):
    """Output depends on Python state the trace bakes in: graph and module disagree."""

    def __init__(self) -> None:
        super().__init__()
        self.calls = 0

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        self.calls += 1
        return x * self.calls


class _NotTensors(nn.Module):
    def forward(self, x: torch.Tensor) -> str:
        return "no tensor"


def test_freeze_refuses_a_graph_that_differs_from_its_module():
    with pytest.raises(FreezeError, match="_Counter differs"):
        freeze(_Counter(), (torch.ones(3),))


def test_freeze_wraps_tracing_failures():
    with pytest.raises(FreezeError, match="cannot freeze _NotTensors"):
        freeze(_NotTensors(), (torch.ones(3),))


def test_frozen_branch_restores_the_named_tuple():
    head = NETS["fusion"].camera
    branch = FrozenBranch(freeze(head, (torch.rand(2, 3, 32, 32),)), GaussianLatent)
    out = branch(torch.rand(3, 3, 32, 32))
    assert isinstance(out, GaussianLatent) and out.mu.shape == (3, 4)


@pytest.fixture(scope="module")
def detectors(untrained_checkpoint):
    frozen = MCFFDetector.from_checkpoint(untrained_checkpoint, DetectorConfig(calibration="none"))
    return frozen, frozen.with_config(DetectorConfig(calibration="none", frozen_graphs=False))


@pytest.mark.parametrize("proposals", ["merged", "oracle"])
def test_detector_gives_the_same_detections_frozen_or_eager(detectors, proposals):
    config = DetectorConfig(
        proposals=proposals, calibration="none", score_threshold=0.0, nms_iou_bev=1.0
    )
    frozen, eager = (
        detectors[0].with_config(dataclasses.replace(config, frozen_graphs=flag))
        for flag in (True, False)
    )
    frame = synthetic_frame(6, np.random.default_rng(5))
    a, b = frozen.detect(frame), eager.detect(frame)
    assert len(a) > 0 or proposals == "merged"
    for name in ("boxes", "corners", "lower", "upper", "bbox", "score", "nmi", "mau"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


def test_with_config_switches_between_frozen_and_eager_networks(detectors):
    frozen, eager = detectors
    assert isinstance(frozen._mcff.camera, FrozenBranch) and frozen._proposal_heads is not None
    assert eager._mcff is eager.model and eager._proposal_heads is None
    again = eager.with_config(DetectorConfig(calibration="none"))
    assert isinstance(again._mcff.camera, FrozenBranch)


def test_a_detector_pickles_and_rebuilds_its_graphs(detectors):
    frozen = detectors[0].with_config(
        DetectorConfig(proposals="oracle", calibration="none", score_threshold=0.0)
    )
    copy = pickle.loads(pickle.dumps(frozen))
    assert isinstance(copy._mcff.camera, FrozenBranch)
    frame = synthetic_frame(3, np.random.default_rng(1))
    np.testing.assert_array_equal(copy.detect(frame).upper, frozen.detect(frame).upper)


def test_a_network_that_cannot_be_frozen_runs_eager_with_a_warning(
    untrained_checkpoint, monkeypatch
):
    def refuse(self):
        raise FreezeError("cannot freeze MCFFNet: test")

    monkeypatch.setattr(MCFFNet, "frozen", refuse)
    clear_cache()  # else the graphs another test made for these weights are reused
    with pytest.warns(RuntimeWarning, match="running it eager"):
        detector = MCFFDetector.from_checkpoint(
            untrained_checkpoint, DetectorConfig(calibration="none")
        )
    assert detector._mcff is detector.model
    oracle = DetectorConfig(proposals="oracle", calibration="none", score_threshold=0.0)
    frame = synthetic_frame(3, np.random.default_rng(0))
    assert len(detector.with_config(oracle).detect(frame)) > 0


def test_frozen_graphs_must_be_a_bool():
    with pytest.raises(ValueError, match="DetectorConfig.frozen_graphs must be True or False"):
        DetectorConfig(frozen_graphs="yes")  # type: ignore[arg-type]


def _count_traces(monkeypatch) -> list[int]:
    """Patches ``torch.jit.trace`` to record the intra-op thread count of each call."""
    seen: list[int] = []
    trace = torch.jit.trace

    def recording(*args, **kwargs):
        seen.append(torch.get_num_threads())
        return trace(*args, **kwargs)

    monkeypatch.setattr(torch.jit, "trace", recording)
    return seen


def test_detectors_trace_under_their_configured_thread_count(untrained_checkpoint, monkeypatch):
    # Tracing at torch's default count starts OpenMP's pool, and a process forked
    # after that (AsyncVectorEnv's workers) deadlocks at its first parallel op.
    seen = _count_traces(monkeypatch)
    clear_cache()
    with torch_threads(2):
        detector = MCFFDetector.from_checkpoint(
            untrained_checkpoint, DetectorConfig(calibration="none", num_threads=1)
        )
        oracle = DetectorConfig(
            proposals="merged", calibration="none", score_threshold=0.0, num_threads=1
        )
        detector.with_config(oracle).detect(synthetic_frame(3, np.random.default_rng(0)))
        assert torch.get_num_threads() == 2  # restored after construction and detection
    assert len(seen) >= 4 and set(seen) == {1}, seen  # 3 branches + the proposal network


def test_detectors_of_the_same_weights_share_one_set_of_graphs(
    untrained_checkpoint, tmp_path, monkeypatch
):
    seen = _count_traces(monkeypatch)
    clear_cache()
    config = DetectorConfig(calibration="none", num_threads=1)
    first = MCFFDetector.from_checkpoint(untrained_checkpoint, config)
    traces = len(seen)
    second = MCFFDetector.from_checkpoint(untrained_checkpoint, config)
    assert len(seen) == traces  # nothing traced again
    assert second._mcff is first._mcff and second._proposal_heads is first._proposal_heads
    # The key is the weights, not the file: the same weights under another name share.
    copy = tmp_path / "copy.pt"
    copy.write_bytes(untrained_checkpoint.read_bytes())
    assert MCFFDetector.from_checkpoint(copy, config)._mcff is first._mcff
    # Other weights, or another thread count, get graphs of their own.
    model = MCFFNet(first.model.config)
    model.load_state_dict(first.model.state_dict())
    with torch.no_grad():
        next(model.parameters()).view(-1)[0] += 1.0
    proposal_net = ProposalNet(
        first.proposal_net.config, generator=torch.Generator().manual_seed(1)
    )
    other = MCFFDetector(model, proposal_net, first.lidar_config, config=config)
    assert other._mcff is not first._mcff and other._proposal_heads is not first._proposal_heads
    two = MCFFDetector.from_checkpoint(
        untrained_checkpoint, dataclasses.replace(config, num_threads=2)
    )
    assert two._mcff is not first._mcff
    assert cache_size() == 6  # (mcff, proposal net) x (first, other, two threads)


def test_state_digest_follows_the_weights():
    net = _net()
    before = state_digest(net)
    assert state_digest(_net()) == before  # same seed, same weights
    with torch.no_grad():
        next(net.parameters()).view(-1)[0] += 1e-6
    assert state_digest(net) != before


def test_the_cache_is_bounded_and_keeps_failures_out():
    clear_cache()
    built: list[int] = []
    for k in range(GRAPH_CACHE_SIZE + 3):
        assert cached(("test", k), lambda k=k: built.append(k) or k) == k
    assert cache_size() == GRAPH_CACHE_SIZE
    assert cached(("test", GRAPH_CACHE_SIZE + 2), lambda: -1) == GRAPH_CACHE_SIZE + 2
    assert cached(("test", 0), lambda: -1) == -1  # the oldest was dropped

    def fail():
        raise FreezeError("test")

    with pytest.raises(FreezeError):
        cached(("test", "fail"), fail)
    assert ("test", "fail") not in frozen_module._CACHE
    clear_cache()
    assert cache_size() == 0
