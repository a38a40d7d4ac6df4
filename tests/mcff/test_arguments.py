"""The argparse types shared by every ``mcff`` command group."""

from __future__ import annotations

import argparse

import pytest

from mcff.arguments import key_value


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("crop_size_px=32", ("crop_size_px", 32)),
        ("lr=1e-3", ("lr", 1e-3)),
        ("widths=[8,16]", ("widths", [8, 16])),
        ('camera={"width_px": 208}', ("camera", {"width_px": 208})),
        ("flag=true", ("flag", True)),
        ("road_renderer=tinyrenderer", ("road_renderer", "tinyrenderer")),  # not JSON: a string
        ("note=a=b", ("note", "a=b")),  # only the first '=' splits
        ("empty=", ("empty", "")),
    ],
)
def test_key_value_parses_json_where_it_can(text, expected):
    assert key_value(text) == expected


@pytest.mark.parametrize("text", ["no_equals", "=3", ""])
def test_key_value_needs_a_key_and_an_equals_sign(text):
    with pytest.raises(argparse.ArgumentTypeError, match="expected KEY=VALUE"):
        key_value(text)
