"""The bounds probe: widened and permuted observations, the blind view, shifts in closed form."""

from __future__ import annotations

import numpy as np
import pytest
from sensitivity import (
    BLIND_VIEW,
    FEATURE_GROUPS,
    OBSERVED,
    QUANTILE_GROUPS,
    FeatureGroup,
    action_sensitivity,
    at_quantile,
    permutation_sensitivity,
    permuted,
    quantile_sensitivity,
)

from agents.policies.constant import ACTION_INDEX
from agents.probe import sb3_action_probs, stack_observations, widened
from mcff_gym.observation import (
    EGO_SPEED,
    OBJ_DX,
    OBJ_HALF_X,
    OBJ_MAU,
    OBJ_NMI,
    OBJ_SCORE,
    SCENE_COUNT,
    SCENE_MAU,
    SCENE_NMI,
    UNCERTAINTY_FEATURES,
    WIDTH_FEATURES,
    without_uncertainty,
)

K, F, A = 4, 14, 5
SLOWER = ACTION_INDEX["SLOWER"]


def _batch(b: int = 6, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    mask = np.zeros((b, K), dtype=np.float32)
    counts = rng.integers(1, K + 1, size=b)
    for i, c in enumerate(counts):
        mask[i, :c] = 1.0
    objects = rng.uniform(0.0, 0.4, size=(b, K, F)).astype(np.float32) * mask[..., None]
    return {
        "ego": rng.uniform(-1, 1, size=(b, 6)).astype(np.float32),
        "objects": objects,
        "mask": mask,
        "scene": rng.uniform(0.0, 0.4, size=(b, 3)).astype(np.float32),
    }


def _softmax(logits: np.ndarray) -> np.ndarray:
    e = np.exp(logits)
    return e / e.sum(axis=1, keepdims=True)


def _slows_with_mau(observations: dict[str, np.ndarray]) -> np.ndarray:
    """Softmax with logit 10 * (the nearest object's MAU feature) on SLOWER, 0 elsewhere."""
    logits = np.zeros((len(observations["mask"]), A))
    logits[:, SLOWER] = 10.0 * observations["objects"][:, 0, OBJ_MAU]
    return _softmax(logits)


def _ignores_uncertainty(observations: dict[str, np.ndarray]) -> np.ndarray:
    logits = np.zeros((len(observations["mask"]), A))
    logits[:, SLOWER] = 10.0 * observations["objects"][:, 0, OBJ_DX]
    logits[:, 0] = observations["ego"][:, 0]
    return _softmax(logits)


def test_widened_scales_the_widths_only_and_clips_them() -> None:
    obs = _batch()
    obs["objects"][0, 0, OBJ_MAU] = 0.3
    before = {k: v.copy() for k, v in obs.items()}
    wide = widened(obs, 4.0)
    widths = list(WIDTH_FEATURES)
    np.testing.assert_allclose(
        wide["objects"][..., widths], np.minimum(4 * obs["objects"][..., widths], 1)
    )
    assert wide["objects"][0, 0, OBJ_MAU] == 1.0  # 1.2 clipped into the Box
    others = [c for c in range(F) if c not in widths]
    np.testing.assert_array_equal(wide["objects"][..., others], obs["objects"][..., others])
    np.testing.assert_allclose(
        wide["scene"][:, SCENE_MAU], np.minimum(4 * obs["scene"][:, SCENE_MAU], 1)
    )
    np.testing.assert_array_equal(wide["scene"][:, [SCENE_NMI, SCENE_COUNT]], obs["scene"][:, 1:])
    assert not wide["objects"][obs["mask"] == 0].any()  # empty slots stay empty
    for key in obs:
        np.testing.assert_array_equal(obs[key], before[key])  # the input is untouched
    np.testing.assert_array_equal(widened(obs, 1.0)["objects"], obs["objects"])
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="factor"):
            widened(obs, bad)


def test_a_policy_that_ignores_the_bounds_does_not_move() -> None:
    rows = action_sensitivity(_ignores_uncertainty, _batch(), factors=(2.0, 4.0))
    assert [r.variant for r in rows] == [OBSERVED, "widths x2", "widths x4", BLIND_VIEW]
    for r in rows:
        assert r.total_variation == pytest.approx(0.0, abs=1e-12) and r.changed == 0.0
        np.testing.assert_allclose(r.probs, rows[0].probs)


def test_the_shift_of_a_policy_that_reads_the_mau_matches_its_closed_form() -> None:
    obs = _batch(b=1)
    obs["objects"][0, 0, OBJ_MAU] = 0.1  # logit 1 observed, 2 at x2, 0 blind
    rows = action_sensitivity(_slows_with_mau, obs, factors=(2.0,))

    def p_slower(logit: float) -> float:
        return float(np.exp(logit) / (np.exp(logit) + A - 1))

    observed, wide, blind = rows
    assert observed.p("SLOWER") == pytest.approx(p_slower(1.0))
    assert wide.p("SLOWER") == pytest.approx(p_slower(2.0))
    assert blind.p("SLOWER") == pytest.approx(1 / A)
    # Total variation between two such rows: the SLOWER mass moved, |dp|.
    assert wide.total_variation == pytest.approx(p_slower(2.0) - p_slower(1.0))
    assert blind.total_variation == pytest.approx(p_slower(1.0) - 1 / A)
    assert (observed.changed, wide.changed) == (0.0, 0.0)  # SLOWER stays the most probable
    assert blind.changed == 1.0  # a five-way tie: argmax falls back to action 0


def test_the_blind_view_is_what_the_blind_perception_zeroes() -> None:
    obs = _batch()
    seen: list[dict[str, np.ndarray]] = []

    def record(o: dict[str, np.ndarray]) -> np.ndarray:
        seen.append(o)
        return np.full((len(o["mask"]), A), 1 / A)

    action_sensitivity(record, obs, factors=())
    blind = seen[-1]
    assert not blind["objects"][..., list(UNCERTAINTY_FEATURES)].any()
    assert not blind["scene"][:, [SCENE_MAU, SCENE_NMI]].any()
    np.testing.assert_array_equal(blind["scene"][:, SCENE_COUNT], obs["scene"][:, SCENE_COUNT])
    assert blind["objects"][..., OBJ_NMI].sum() == 0 and obs["objects"][..., OBJ_HALF_X].any()


def _sorted_rows(rows: np.ndarray) -> np.ndarray:
    return rows[np.lexsort(rows.T[::-1])]


def test_permuted_moves_whole_rows_among_the_valid_slots_only() -> None:
    obs = _batch(b=8, seed=1)
    before = {k: v.copy() for k, v in obs.items()}
    group = FEATURE_GROUPS["widths"]
    shuffled = permuted(obs, group, np.random.default_rng(0))
    valid = obs["mask"] > 0
    columns = list(group.objects)
    old, new = obs["objects"][valid][:, columns], shuffled["objects"][valid][:, columns]
    assert not np.array_equal(old, new)  # 8 frames, at least 8 slots: some row moved
    np.testing.assert_array_equal(_sorted_rows(old), _sorted_rows(new))  # the same rows, whole
    others = [c for c in range(F) if c not in columns]
    np.testing.assert_array_equal(shuffled["objects"][..., others], obs["objects"][..., others])
    assert not shuffled["objects"][~valid].any()  # empty slots stay empty
    np.testing.assert_array_equal(shuffled["scene"], obs["scene"])
    for key in obs:
        np.testing.assert_array_equal(obs[key], before[key])  # the input is untouched

    scene = permuted(obs, FEATURE_GROUPS["scene MAU, NMI"], np.random.default_rng(0))
    np.testing.assert_array_equal(scene["objects"], obs["objects"])
    np.testing.assert_array_equal(scene["scene"][:, SCENE_COUNT], obs["scene"][:, SCENE_COUNT])
    pairs = obs["scene"][:, [SCENE_MAU, SCENE_NMI]]
    moved = scene["scene"][:, [SCENE_MAU, SCENE_NMI]]
    assert not np.array_equal(pairs, moved)
    np.testing.assert_array_equal(_sorted_rows(pairs), _sorted_rows(moved))

    ego = permuted(obs, FEATURE_GROUPS["ego speed"], np.random.default_rng(0))
    assert not np.array_equal(ego["ego"][:, EGO_SPEED], obs["ego"][:, EGO_SPEED])
    np.testing.assert_array_equal(
        np.sort(ego["ego"][:, EGO_SPEED]), np.sort(obs["ego"][:, EGO_SPEED])
    )
    others = [c for c in range(6) if c != EGO_SPEED]
    np.testing.assert_array_equal(ego["ego"][:, others], obs["ego"][:, others])
    np.testing.assert_array_equal(ego["objects"], obs["objects"])


def test_only_the_group_a_policy_reads_moves_it_by_the_closed_form() -> None:
    def slows_with_nmi(o: dict[str, np.ndarray]) -> np.ndarray:
        logits = np.zeros((len(o["mask"]), A))
        logits[:, SLOWER] = 10.0 * o["objects"][:, 0, OBJ_NMI]
        return _softmax(logits)

    obs = _batch(b=10, seed=2)
    rows = permutation_sensitivity(slows_with_nmi, obs, np.random.default_rng(4))
    assert [r.variant for r in rows] == [OBSERVED] + [f"permuted {g}" for g in FEATURE_GROUPS]
    for r in rows:
        if r.variant != "permuted NMI":
            assert r.total_variation == pytest.approx(0.0, abs=1e-12), r.variant
    # Only the SLOWER logit changes, so a frame's total variation is |dP(SLOWER)|.
    only = {"NMI": FEATURE_GROUPS["NMI"]}
    (_, nmi) = permutation_sensitivity(slows_with_nmi, obs, np.random.default_rng(4), only)
    shown = permuted(obs, FEATURE_GROUPS["NMI"], np.random.default_rng(4))
    dp = slows_with_nmi(shown)[:, SLOWER] - slows_with_nmi(obs)[:, SLOWER]
    assert nmi.total_variation == pytest.approx(np.abs(dp).mean()) and nmi.total_variation > 0
    assert nmi.p("SLOWER") == pytest.approx(slows_with_nmi(shown)[:, SLOWER].mean())
    again = permutation_sensitivity(slows_with_nmi, obs, np.random.default_rng(4), only)
    assert again[1].total_variation == nmi.total_variation  # the seed fixes the permutation


def test_the_blind_view_has_no_uncertainty_to_permute() -> None:
    def reads_everything(o: dict[str, np.ndarray]) -> np.ndarray:
        logits = np.zeros((len(o["mask"]), A))
        logits[:, SLOWER] = 3.0 * o["objects"].sum(axis=(1, 2)) + 3.0 * o["scene"].sum(axis=1)
        return _softmax(logits)

    blind = without_uncertainty(_batch(b=10, seed=3))
    rows = {
        r.variant: r
        for r in permutation_sensitivity(reads_everything, blind, np.random.default_rng(0))
    }
    for name in ("widths", "NMI", "scene MAU, NMI"):
        assert rows[f"permuted {name}"].total_variation == 0.0
    # The score rows move between slots of different frames, so the sums change.
    assert rows["permuted score"].total_variation > 0.0
    assert blind["objects"][..., OBJ_SCORE].any()


def test_at_quantile_sets_the_valid_slots_to_the_batch_quantile() -> None:
    obs = _batch(b=8, seed=5)
    before = {k: v.copy() for k, v in obs.items()}
    valid = obs["mask"] > 0
    columns = list(WIDTH_FEATURES)
    for q in (0.0, 0.9, 1.0):
        shown = at_quantile(obs, FEATURE_GROUPS["widths"], q)
        expected = np.quantile(obs["objects"][valid][:, columns], q, axis=0)
        np.testing.assert_allclose(
            shown["objects"][valid][:, columns], np.tile(expected, (valid.sum(), 1)), rtol=1e-6
        )
        assert not shown["objects"][~valid].any()
        others = [c for c in range(F) if c not in columns]
        np.testing.assert_array_equal(shown["objects"][..., others], obs["objects"][..., others])
    top = at_quantile(obs, FEATURE_GROUPS["widths"], 1.0)["objects"][valid][:, OBJ_MAU]
    assert np.all(top == obs["objects"][valid][:, OBJ_MAU].max())  # q = 1 is the batch's maximum
    scene = at_quantile(obs, FEATURE_GROUPS["scene MAU, NMI"], 0.5)["scene"]
    np.testing.assert_allclose(
        scene[:, SCENE_NMI], np.median(obs["scene"][:, SCENE_NMI]), rtol=1e-6
    )
    np.testing.assert_array_equal(scene[:, SCENE_COUNT], obs["scene"][:, SCENE_COUNT])
    for key in obs:
        np.testing.assert_array_equal(obs[key], before[key])
    for bad in (-0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match=r"q must be in \[0, 1\]"):
            at_quantile(obs, FEATURE_GROUPS["NMI"], bad)


def test_the_quantile_probe_gives_the_direction_in_closed_form() -> None:
    obs = _batch(b=10, seed=6)
    rows = {r.variant: r for r in quantile_sensitivity(_slows_with_mau, obs)}
    assert list(rows) == [OBSERVED] + [f"{g} at q{q}" for g in QUANTILE_GROUPS for q in (0.1, 0.9)]
    valid = obs["mask"] > 0

    def p_slower(mau: float) -> float:
        return float(np.exp(10 * mau) / (np.exp(10 * mau) + A - 1))

    for q in (0.1, 0.9):
        # Every frame's nearest slot gets the quantile, so every frame answers alike.
        mau = float(np.quantile(obs["objects"][valid][:, OBJ_MAU], q))
        assert rows[f"widths at q{q}"].p("SLOWER") == pytest.approx(p_slower(mau), rel=1e-5)
    assert rows["widths at q0.9"].p("SLOWER") > rows["widths at q0.1"].p("SLOWER")
    for name in ("NMI", "score", "ego speed", "scene MAU, NMI"):
        assert rows[f"{name} at q0.9"].total_variation == pytest.approx(0.0, abs=1e-12)
    # Blind, the widths are 0 in every slot: each quantile is 0 and nothing moves.
    blind = quantile_sensitivity(_slows_with_mau, without_uncertainty(obs))
    assert all(r.total_variation == pytest.approx(0.0, abs=1e-12) for r in blind)


def test_a_feature_group_names_what_it_refuses() -> None:
    with pytest.raises(ValueError, match="at least one"):
        FeatureGroup()
    with pytest.raises(ValueError, match=r"FeatureGroup.ego must be indices in \[0, 6\)"):
        FeatureGroup(ego=(6,))
    with pytest.raises(ValueError, match=r"FeatureGroup.objects must be indices in \[0, 14\)"):
        FeatureGroup(objects=(14,))
    with pytest.raises(ValueError, match=r"FeatureGroup.scene must be indices in \[0, 3\)"):
        FeatureGroup(scene=(-1,))
    with pytest.raises(ValueError, match="FeatureGroup.objects must be indices"):
        FeatureGroup(objects=(True,))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="repeats"):
        FeatureGroup(objects=(OBJ_NMI, OBJ_NMI))
    with pytest.raises(ValueError, match="non-empty batch"):
        obs = _batch()
        permutation_sensitivity(
            _slows_with_mau, {k: v[:0] for k, v in obs.items()}, np.random.default_rng(0)
        )


def test_bad_inputs_are_refused() -> None:
    obs = _batch()
    with pytest.raises(ValueError, match="non-empty batch"):
        action_sensitivity(_slows_with_mau, {k: v[:0] for k, v in obs.items()})
    with pytest.raises(ValueError, match=r"\(6, A\)"):
        action_sensitivity(lambda o: np.full((2, A), 1 / A), obs)
    with pytest.raises(ValueError, match="summing to 1"):
        action_sensitivity(lambda o: np.full((len(o["mask"]), A), 0.5), obs)
    with pytest.raises(ValueError, match="no observations"):
        stack_observations([])


def test_sb3_probs_are_the_ppo_distribution_and_dqn_is_refused() -> None:
    import gymnasium as gym
    import torch
    from stable_baselines3 import DQN, PPO

    env = gym.make("MCFFDriveOracle-v0", vehicles_count=3, max_objects=K)
    try:
        frames = [env.reset(seed=s)[0] for s in range(3)]
        ppo = PPO("MultiInputPolicy", env, seed=0, device="cpu", n_steps=8, batch_size=8)
        dqn = DQN("MultiInputPolicy", env, seed=0, device="cpu", buffer_size=10)
    finally:
        env.close()
    batch = stack_observations(frames)
    assert batch["objects"].shape == (3, K, F)
    probs = sb3_action_probs(ppo)(batch)
    assert probs.shape == (3, A)
    for i, frame in enumerate(frames):
        tensor, _ = ppo.policy.obs_to_tensor(frame)
        with torch.no_grad():
            dist = ppo.policy.get_distribution(tensor).distribution
        assert isinstance(dist, torch.distributions.Categorical)
        np.testing.assert_allclose(probs[i], dist.probs.numpy().reshape(-1), rtol=1e-6)
    with pytest.raises(ValueError, match="DQN has no action distribution"):
        sb3_action_probs(dqn)
