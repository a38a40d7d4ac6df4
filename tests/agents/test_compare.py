"""Paired crash counts, McNemar's exact test and the labels of ``mcff agent compare``."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest

from agents.compare import (
    MAX_SIGN_FLIP_PAIRS,
    mcnemar_exact_p,
    paired_collisions,
    paired_table,
    sign_flip_p,
    unique_labels,
    weather_table,
)


def report(crashes: list[bool], seeds: list[int]) -> dict[str, Any]:
    episodes = [{"seed": s, "crashed": c} for s, c in zip(seeds, crashes, strict=True)]
    return {"policy": "p", "presets": {"mix": {"episodes": episodes, "metrics": {}}}}


def test_mcnemar_closed_forms() -> None:
    # 2 vs 10 discordant pairs: 2 * (C(12,0) + C(12,1) + C(12,2)) / 2^12.
    assert mcnemar_exact_p(2, 10) == pytest.approx(2 * (1 + 12 + 66) / 4096)
    assert mcnemar_exact_p(10, 2) == mcnemar_exact_p(2, 10)
    assert mcnemar_exact_p(0, 0) == 1.0
    assert mcnemar_exact_p(3, 3) == 1.0  # capped, never above 1
    assert mcnemar_exact_p(0, 8) == pytest.approx(2 / 256)
    assert math.isclose(mcnemar_exact_p(0, 1), 1.0)
    with pytest.raises(ValueError, match=">= 0"):
        mcnemar_exact_p(-1, 2)


def test_sign_flip_known_values() -> None:
    # [1, 2, 3]: only all-plus and all-minus reach |sum| 6, 2 of 8 patterns.
    assert sign_flip_p([1.0, 2.0, 3.0]) == 0.25
    # [1, 2, 3, -0.5]: |sum| 5.5 is reached by (1, 2, 3, +-0.5) and their negatives.
    assert sign_flip_p([1.0, 2.0, 3.0, -0.5]) == 4 / 16
    assert sign_flip_p([0.02] * 8) == 2 / 256  # the floor of eight pairs
    assert sign_flip_p([-0.02] * 8) == 2 / 256  # two-sided
    assert sign_flip_p([0.0, 0.0]) == 1.0 and sign_flip_p([1.0, -1.0]) == 1.0
    assert sign_flip_p([0.5]) == 1.0  # one pair can never reject
    # A zero difference ties under either sign, in floats that do not add exactly.
    assert sign_flip_p([0.1, 0.2, 0.3, 0.0]) == 4 / 16
    assert sign_flip_p([0.1, 0.2, -0.3]) == 1.0  # a mean of 0
    for bad in ([], [0.1] * (MAX_SIGN_FLIP_PAIRS + 1)):
        with pytest.raises(ValueError, match="differences, got"):
            sign_flip_p(bad)
    with pytest.raises(ValueError, match="finite"):
        sign_flip_p([0.1, float("nan")])


def test_pairs_count_discordant_crashes_on_shared_seeds_only() -> None:
    seeds = [11, 12, 13, 14, 15]
    a = report([True, False, False, True, False], seeds)
    b = report([True, True, True, False, False], seeds)
    other = report([True, True, True, True, True], [1, 2, 3, 4, 5])
    rows = paired_collisions([("A", a), ("B", b), ("C", other)])
    assert len(rows) == 1  # C met other traffic: never paired
    row = rows[0]
    assert (row["a"], row["b"], row["episodes"]) == ("A", "B", 5)
    assert (row["both"], row["only_a"], row["only_b"]) == (1, 1, 2)
    assert row["p"] == pytest.approx(mcnemar_exact_p(1, 2))
    assert "| A | B | mix | 5 | 1 | 1 | 2 |" in paired_table(rows)
    assert paired_table([]) == ""


def test_repeated_labels_get_their_file_stem() -> None:
    paths = [Path("e/dqn_mcff_s0.json"), Path("e/dqn_mcff_s1.json"), Path("e/rule.json")]
    labels = unique_labels(["dqn (mcff)", "dqn (mcff)", "rule (mcff)"], paths)
    assert labels == ["dqn (mcff) [dqn_mcff_s0]", "dqn (mcff) [dqn_mcff_s1]", "rule (mcff)"]
    assert unique_labels(["a", "b"], [Path("x.json"), Path("y.json")]) == ["a", "b"]


def test_weather_table_counts_crashes_per_drawn_weather() -> None:
    a = report([True, False, True, False], [1, 2, 3, 4])
    weathers = ["fog", "fog", "clear", "rain"]
    speeds = [10.0, 13.0, 20.0, 18.0]
    for episode, weather, speed in zip(
        a["presets"]["mix"]["episodes"], weathers, speeds, strict=True
    ):
        episode["weather"] = weather
        episode["mean_speed_mps"] = speed
    table = weather_table([("A", a), ("old", report([True], [1]))])  # "old" records no weather
    assert "| policy | preset | clear | fog | rain |" in table
    assert "| A | mix | 1 / 1, 20.0 | 1 / 2, 11.5 | 0 / 1, 18.0 |" in table
    assert "old" not in table
    assert weather_table([("old", report([True], [1]))]) == ""
