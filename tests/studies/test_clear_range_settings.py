"""studies/clear_range_settings.py: settings compared per weather on a simulated detector."""

from __future__ import annotations

import argparse

import numpy as np
import pytest
from clear_range_settings import compare_settings, markdown, parse_setting

from detector.conformal.clear_range import VisibleCars


def simulate(rng: np.random.Generator, n: int) -> tuple[VisibleCars, np.ndarray, np.ndarray]:
    """Clear frames find cars to ~70 m, fog frames to ~25 m; fog shows non-linearly in phi."""
    fog = rng.uniform(size=n) < 0.3
    sign = np.where(rng.uniform(size=n) < 0.5, -1.0, 1.0)
    phi = np.column_stack([1.5 * fog * sign + 0.1 * rng.standard_normal(n), rng.standard_normal(n)])
    # The study reads 11 condition features by name; pad with noise columns.
    phi = np.column_stack([phi, rng.standard_normal((n, 9))])
    counts = rng.poisson(6.0, n)
    frame = np.repeat(np.arange(n), counts)
    z = rng.uniform(3.0, 75.0, len(frame))
    p = 1.0 / (1.0 + np.exp((z - np.where(fog[frame], 25.0, 70.0)) / 4.0))
    detected = rng.uniform(size=len(frame)) < p
    cars = VisibleCars(
        frame=frame,
        x=rng.uniform(-11.0, 11.0, len(frame)),
        z=z,
        match_score=np.where(
            detected, np.clip(p + 0.1 * rng.standard_normal(len(p)), 0, 1), -np.inf
        ),
        contained=detected,
        n_frames=n,
    )
    return cars, phi, np.where(fog, "fog", "clear")


def test_condition_groups_account_for_more_fog_cars_than_one_pooled_factor() -> None:
    rng = np.random.default_rng(0)
    cal_cars, cal_phi, _ = simulate(rng, 2500)
    val = simulate(rng, 3000)
    rows = compare_settings((cal_cars, cal_phi), val, [("range", 1), ("condition", 4)])
    assert [r["setting"] for r in rows] == ["range:1", "condition:4"]
    pooled, grouped = rows
    assert set(pooled) == {"setting", "lambda", "all", "clear", "fog"}
    assert pooled["all"]["cars"] == pooled["clear"]["cars"] + pooled["fog"]["cars"]
    assert grouped["fog"]["accounted"] > pooled["fog"]["accounted"] + 0.02
    table = markdown(rows)
    assert table.count("\n| ") == 2 and "| condition:4 |" in table


def test_parse_setting() -> None:
    assert parse_setting("condition:4") == ("condition", 4)
    for bad in ("weather:2", "range:0", "range", "range:x"):
        with pytest.raises(argparse.ArgumentTypeError):
            parse_setting(bad)
