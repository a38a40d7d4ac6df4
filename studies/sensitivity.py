"""Does a policy read the bounds? Its action probabilities when the uncertainty it sees changes.

A probe of trained policies, not a training tool. The same observations are
shown to a policy as observed, with every bound width multiplied by a factor
(the objects' half-widths and MAU and the scene's mean MAU, clipped into their
Box: what wider conformal bounds would read; ``agents.probe.widened``, the
edit ``mcff agent probe`` makes), and as ``perception="blind"``
shows them (``mcff_gym.observation.without_uncertainty``). A policy that
ignores the uncertainty features gives the same action distribution for each;
the mean total-variation distance from the observed distribution says how far
it moves, and ``P(SLOWER)`` in which direction.

Scaling the widths shows a policy values it never met in training. The
permutation probe does not: one group of features at a time (``FEATURE_GROUPS``)
is shuffled across the batch (Breiman's permutation importance, on the action
distribution), so every value shown is one the perception produced, only cut
from the frame and the object it belonged to. It says how much a policy
reads a group, not in which direction; the quantile probe does: every frame
with the group set to a low and a high quantile of the values observed.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from agents.policies.constant import ACTION_INDEX
from agents.probe import ActionProbs, widened
from mcff_gym.observation import (
    EGO_FEATURES,
    EGO_SPEED,
    OBJ_DX,
    OBJ_DY,
    OBJ_NMI,
    OBJ_SCORE,
    OBJ_VX,
    OBJ_VY,
    OBJECT_FEATURES,
    SCENE_FEATURES,
    SCENE_UNCERTAINTY,
    WIDTH_FEATURES,
    without_uncertainty,
)

OBSERVED = "observed"
BLIND_VIEW = "blind view"


@dataclass(frozen=True)
class Sensitivity:
    """One variant of the observations: mean action probabilities and the shift from observed.

    ``probs`` (A,) mean over observations; ``total_variation`` the mean over
    observations of ``0.5 * sum |p - p_observed|`` (0 for the observed
    variant); ``changed`` the fraction whose most probable action differs.
    """

    variant: str
    probs: np.ndarray
    total_variation: float
    changed: float

    def p(self, action: str) -> float:
        """Mean probability of an action by highway-env's name (e.g. ``"SLOWER"``)."""
        return float(self.probs[ACTION_INDEX[action]])


def variant_names(factors: Sequence[float]) -> list[str]:
    """The variants ``action_sensitivity`` returns, in order (observed, ``"widths x2"``, blind)."""
    return [OBSERVED, *(f"widths x{f:g}" for f in factors), BLIND_VIEW]


def action_sensitivity(
    action_probs: ActionProbs,
    observations: dict[str, np.ndarray],
    factors: Sequence[float] = (2.0, 4.0),
) -> list[Sensitivity]:
    """The observed variant, one per width factor (``"widths x2"``), then the blind view.

    ``observations`` batched, (B, ...) per key, B >= 1.
    """
    _, *names, blind = variant_names(factors)

    def shown() -> Iterator[tuple[str, dict[str, np.ndarray]]]:
        for name, factor in zip(names, factors, strict=True):
            yield name, widened(observations, factor)
        yield blind, without_uncertainty(observations)

    return _answers(action_probs, observations, shown())


@dataclass(frozen=True)
class FeatureGroup:
    """Observation entries that one permutation moves together.

    ``objects``: columns of ``"objects"`` (``OBJ_*``), shuffled as one row per
    valid slot across all the batch's frames and slots; ``scene`` and ``ego``:
    entries of ``"scene"`` (``SCENE_*``) and ``"ego"`` (``EGO_*``), shuffled as
    one row per frame.
    """

    objects: tuple[int, ...] = ()
    scene: tuple[int, ...] = ()
    ego: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if not (self.objects or self.scene or self.ego):
            raise ValueError("FeatureGroup needs at least one objects, scene or ego index")
        for field, columns, size in (
            ("objects", self.objects, OBJECT_FEATURES),
            ("scene", self.scene, SCENE_FEATURES),
            ("ego", self.ego, EGO_FEATURES),
        ):
            if not all(type(c) is int and 0 <= c < size for c in columns):
                raise ValueError(
                    f"FeatureGroup.{field} must be indices in [0, {size}), got {columns}"
                )
            if len(set(columns)) != len(columns):
                raise ValueError(f"FeatureGroup.{field} repeats an index: {columns}")


FEATURE_GROUPS: dict[str, FeatureGroup] = {
    "widths": FeatureGroup(objects=WIDTH_FEATURES),
    "NMI": FeatureGroup(objects=(OBJ_NMI,)),
    "scene MAU, NMI": FeatureGroup(scene=SCENE_UNCERTAINTY),
    "score": FeatureGroup(objects=(OBJ_SCORE,)),
    # Three a driving policy must read, as yardsticks for the others.
    "relative velocity": FeatureGroup(objects=(OBJ_VX, OBJ_VY)),
    "position": FeatureGroup(objects=(OBJ_DX, OBJ_DY)),
    "ego speed": FeatureGroup(ego=(EGO_SPEED,)),
}
"""The permutation probe's groups, disjoint: the objects' uncertainty (widths, NMI),
the scene's, the detection score, and three yardsticks."""


def permuted(
    observations: dict[str, np.ndarray], group: FeatureGroup, rng: np.random.Generator
) -> dict[str, np.ndarray]:
    """A copy of a batched observation with ``group``'s entries shuffled across the batch.

    ``objects`` (B, K, 14): the group's columns of the valid slots (``mask``
    (B, K) > 0) are permuted as rows, so a slot gets all of them from one
    valid slot (drawn at random, its own included); invalid slots stay 0.
    ``scene`` (B, 3) and ``ego`` (B, 6): the group's entries are permuted
    across frames. The other entries are shared, not copied.
    """
    return _with_rows(observations, group, lambda rows: rows[rng.permutation(len(rows))])


def at_quantile(
    observations: dict[str, np.ndarray], group: FeatureGroup, q: float
) -> dict[str, np.ndarray]:
    """A copy of a batched observation with each of ``group``'s entries at its ``q``-quantile.

    The quantile of each column is taken over the batch: over the valid slots
    for ``objects`` (B, K, 14), over the frames for ``scene`` (B, 3) and
    ``ego`` (B, 6); invalid slots stay 0. Every value shown is one the batch
    reaches, so unlike ``widened`` nothing leaves the range the policy met.
    """
    if not (np.isfinite(q) and 0.0 <= q <= 1.0):
        raise ValueError(f"q must be in [0, 1], got {q!r}")

    def constant(rows: np.ndarray) -> np.ndarray:
        if len(rows) == 0:
            return rows
        return np.broadcast_to(np.quantile(rows, q, axis=0), rows.shape).astype(rows.dtype)

    return _with_rows(observations, group, constant)


def _with_rows(
    observations: dict[str, np.ndarray],
    group: FeatureGroup,
    transform: Callable[[np.ndarray], np.ndarray],
) -> dict[str, np.ndarray]:
    """A copy with ``transform`` applied to the group's rows: (N, g) -> (N, g) per entry key.

    The rows are the valid slots' group columns of ``objects``, then the
    frames' group entries of ``scene``, then of ``ego``.
    """
    shown = dict(observations)
    if group.objects:
        objects = np.array(observations["objects"], copy=True)
        valid = np.asarray(observations["mask"]) > 0
        columns = list(group.objects)
        block = objects[..., columns]
        block[valid] = transform(block[valid])
        objects[..., columns] = block
        shown["objects"] = objects
    for key, columns in (("scene", list(group.scene)), ("ego", list(group.ego))):
        if columns:
            values = np.array(observations[key], copy=True)
            values[:, columns] = transform(values[:, columns])
            shown[key] = values
    return shown


def permutation_sensitivity(
    action_probs: ActionProbs,
    observations: dict[str, np.ndarray],
    rng: np.random.Generator,
    groups: Mapping[str, FeatureGroup] = FEATURE_GROUPS,
) -> list[Sensitivity]:
    """The observed variant, then one per group with its entries permuted (``"permuted NMI"``).

    ``observations`` batched, (B, ...) per key, B >= 1; one permutation per group,
    drawn from ``rng`` in the order of ``groups``.
    """
    # A generator: each permutation is drawn when its variant is answered, in group order.
    shown = ((f"permuted {name}", permuted(observations, g, rng)) for name, g in groups.items())
    return _answers(action_probs, observations, shown)


QUANTILE_GROUPS: tuple[str, ...] = ("widths", "NMI", "scene MAU, NMI", "score", "ego speed")
"""The ``FEATURE_GROUPS`` whose quantiles have an order worth reading (not positions)."""


def quantile_sensitivity(
    action_probs: ActionProbs,
    observations: dict[str, np.ndarray],
    groups: Mapping[str, FeatureGroup] | None = None,
    quantiles: Sequence[float] = (0.1, 0.9),
) -> list[Sensitivity]:
    """The observed variant, then per group one per quantile (``"widths at q0.9"``).

    A partial dependence (Friedman 2001) on the action distribution: every
    frame with the group at the batch's ``q``-quantile (``at_quantile``), so
    ``P(SLOWER)`` at q0.9 against q0.1 says which way the group pushes the
    policy, within the values it met. ``groups`` defaults to ``QUANTILE_GROUPS``.
    """
    if groups is None:
        groups = {name: FEATURE_GROUPS[name] for name in QUANTILE_GROUPS}
    shown = (
        (f"{name} at q{q:g}", at_quantile(observations, group, q))
        for name, group in groups.items()
        for q in quantiles
    )
    return _answers(action_probs, observations, shown)


def _answers(
    action_probs: ActionProbs,
    observations: dict[str, np.ndarray],
    shown: Iterable[tuple[str, dict[str, np.ndarray]]],
) -> list[Sensitivity]:
    """The observed variant, then one row per ``(variant, observations shown)``, in order."""
    n = _batch_size(observations)
    base = _checked_probs(action_probs(observations), n)
    rows = [_shift(OBSERVED, base, base)]
    for name, obs in shown:
        rows.append(_shift(name, _checked_probs(action_probs(obs), n), base))
    return rows


def _shift(variant: str, probs: np.ndarray, base: np.ndarray) -> Sensitivity:
    return Sensitivity(
        variant=variant,
        probs=probs.mean(axis=0),
        total_variation=float(0.5 * np.abs(probs - base).sum(axis=1).mean()),
        changed=float(np.mean(probs.argmax(axis=1) != base.argmax(axis=1))),
    )


def _batch_size(observations: dict[str, np.ndarray]) -> int:
    mask = np.asarray(observations["mask"])
    if len(mask) == 0 or mask.ndim != 2:
        raise ValueError("observations must be a non-empty batch: 'mask' of shape (B, K), B >= 1")
    return len(mask)


def _checked_probs(probs: np.ndarray, n: int) -> np.ndarray:
    probs = np.asarray(probs, dtype=np.float64)
    if probs.ndim != 2 or len(probs) != n:
        raise ValueError(f"action_probs must return ({n}, A) probabilities, got {probs.shape}")
    if not (np.all(probs >= 0.0) and np.allclose(probs.sum(axis=1), 1.0, atol=1e-5)):
        raise ValueError("action_probs must return rows of probabilities summing to 1")
    return probs
