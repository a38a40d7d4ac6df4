"""Frozen TorchScript graphs of the detector's networks, for CPU inference.

At K = 5 objects a frame runs a few hundred small tensor ops through the
camera encoder, the PointNet, the decoder and the proposal network; on one CPU
thread each op pays microseconds of Python dispatch, a large share of these
small kernels' own time (the eager path takes 1.10-1.22 times as long). A traced
and frozen graph (``torch.jit.trace`` then ``torch.jit.freeze`` with
``optimize_numerics=False``, so no fold changes the arithmetic) runs the same
ATen kernels from C++: the outputs are bit-identical to the eager modules'
(tested for batch sizes 1-17 and empty frustums), and a frame takes less time
(docs/performance.md).

Tracing records one path through the Python code. The branches traced here
have no data-dependent control flow (their only ``if`` checks static shapes,
which trace time sees as they will always be), with one exception handled by
the caller: the proposal network pads images whose sides are not multiples of
4, so its graph is traced per image size (:class:`FrozenProposalHeads`).

torch 2.13 marks ``torch.jit`` deprecated in favour of ``torch.compile``; on
this project's CPUs inductor took 70 s to compile the camera encoder and ran
no faster (docs/performance.md), so the traced graphs stay, behind
``DetectorConfig.frozen_graphs``, with the eager modules as the fallback.

Memory that tracing takes is not given back when the graphs are dropped:
building a detector with a fresh set of graphs grew the process by about 9 MiB
each time (eager-only builds by under 0.1 MiB), so building and closing
detectors in a loop would grow it without bound.
:func:`cached` keeps the graphs once per process, keyed by what they are made
from (:func:`state_digest` of the weights, the network's config, the thread
count), and detectors of the same weights share them: the graphs hold no state
between calls. :func:`torch_threads` runs the tracing under a given intra-op
thread count: tracing at torch's default count starts OpenMP's thread pool, and
a process forked after that (Gymnasium's ``AsyncVectorEnv`` forks its workers
after building one env in the parent) deadlocks at its first parallel op.
"""

from __future__ import annotations

import hashlib
import threading
import warnings
from collections import OrderedDict
from collections.abc import Callable, Hashable, Iterator
from contextlib import contextmanager
from typing import Any, TypeVar

import torch
from torch import Tensor, nn

T = TypeVar("T")

GRAPH_CACHE_SIZE = 8
"""Most entries :func:`cached` keeps (least recently used dropped first)."""

_CACHE: OrderedDict[Hashable, Any] = OrderedDict()
_CACHE_LOCK = threading.Lock()


def state_digest(module: nn.Module) -> str:
    """A hex digest of ``module``'s state dict: names, dtypes, shapes and bytes.

    Two modules of one class and config with equal digests compute the same
    function, whatever file (or none) their weights came from.
    """
    digest = hashlib.blake2b(digest_size=16)
    for name, tensor in module.state_dict().items():
        value = tensor.detach().cpu().contiguous()
        digest.update(f"{name}|{value.dtype}|{tuple(value.shape)}|".encode())
        digest.update(value.reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def cached(key: Hashable, build: Callable[[], T]) -> T:
    """The process's entry for ``key``, made by ``build()`` on the first call.

    A ``build`` that raises caches nothing. At most :data:`GRAPH_CACHE_SIZE`
    entries are kept, the least recently used dropped first.
    """
    with _CACHE_LOCK:
        if key in _CACHE:
            _CACHE.move_to_end(key)
            return _CACHE[key]  # type: ignore[no-any-return]
        value = build()
        _CACHE[key] = value
        while len(_CACHE) > GRAPH_CACHE_SIZE:
            _CACHE.popitem(last=False)
        return value


def clear_cache() -> None:
    """Drop every cached entry (their graphs are freed once no detector uses them)."""
    with _CACHE_LOCK:
        _CACHE.clear()


def cache_size() -> int:
    """Entries :func:`cached` holds now."""
    return len(_CACHE)


@contextmanager
def torch_threads(num_threads: int | None) -> Iterator[int]:
    """torch's intra-op thread count set to ``num_threads`` inside (None: left as is).

    Yields the count in force; the previous count is restored on exit.
    """
    previous = torch.get_num_threads()
    if num_threads is not None and num_threads != previous:
        torch.set_num_threads(num_threads)
    try:
        yield torch.get_num_threads()
    finally:
        if torch.get_num_threads() != previous:
            torch.set_num_threads(previous)


class FreezeError(RuntimeError):
    """A network could not be traced, or its graph disagreed with the eager module."""


def freeze(module: nn.Module, example_inputs: tuple[Tensor, ...]) -> torch.jit.ScriptModule:
    """The eval-mode ``module`` traced on ``example_inputs`` and frozen.

    The graph's outputs on the example are checked against the eager module's,
    bit for bit; a mismatch or a tracing failure raises :class:`FreezeError`.
    ``module`` itself is left as it was (its training flag included).
    """
    was_training = module.training
    module.eval()
    try:
        with torch.no_grad(), warnings.catch_warnings():
            # The deprecation notice (see the module docstring) and the tracer's notes
            # on the static shape checks, which are what the trace should bake in.
            warnings.simplefilter("ignore", DeprecationWarning)
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            traced = torch.jit.trace(module, example_inputs, check_trace=False)
            graph = torch.jit.freeze(traced, optimize_numerics=False)
            expected = _flat(module(*example_inputs))
            got = _flat(graph(*example_inputs))
    except (RuntimeError, TypeError, ValueError) as exc:
        raise FreezeError(f"cannot freeze {type(module).__name__}: {exc}") from exc
    finally:
        module.train(was_training)
    if len(expected) != len(got) or not all(
        torch.equal(a, b) for a, b in zip(expected, got, strict=True)
    ):
        raise FreezeError(f"the frozen {type(module).__name__} differs from the eager one")
    return graph


def _flat(output: Any) -> list[Tensor]:
    if isinstance(output, Tensor):
        return [output]
    return [t for item in output for t in _flat(item)]


class FrozenBranch(nn.Module):
    """A frozen graph that returns its outputs as ``output_type`` (a NamedTuple),
    as the eager module did (a traced graph returns plain tuples)."""

    def __init__(self, graph: torch.jit.ScriptModule, output_type: Callable[..., Any]) -> None:
        super().__init__()
        self.graph = graph
        self.output_type = output_type

    def forward(self, *inputs: Tensor) -> Any:
        return self.output_type(*self.graph(*inputs))


class FrozenProposalHeads(nn.Module):
    """The proposal network's forward as frozen graphs, one per input shape.

    (B, 3, H, W) images -> ``output_type(*heads)``. The first batch of a new
    shape traces its graph (a fraction of a second); where that fails, that
    shape runs the eager network, with a warning.
    """

    def __init__(self, network: nn.Module, output_type: Callable[..., Any]) -> None:
        super().__init__()
        self.network = network
        self.output_type = output_type
        self.graphs: dict[tuple[int, ...], nn.Module] = {}

    def forward(self, images: Tensor) -> Any:
        key = tuple(images.shape)
        graph = self.graphs.get(key)
        if graph is None:
            try:
                graph = FrozenBranch(freeze(self.network, (images,)), self.output_type)
            except FreezeError as exc:
                warnings.warn(f"{exc}; running it eager", RuntimeWarning, stacklevel=2)
                graph = self.network
            self.graphs[key] = graph
        return graph(images)


__all__ = [
    "GRAPH_CACHE_SIZE",
    "FreezeError",
    "FrozenBranch",
    "FrozenProposalHeads",
    "cache_size",
    "cached",
    "clear_cache",
    "freeze",
    "state_digest",
    "torch_threads",
]
