"""The car-shaped body of every vehicle as a handful of boxes (pure numpy).

Vehicle frame: x forward, y left, z up, metres; the origin is the centre of the
footprint on the ground. A car is a lower body (full length and width, raised
by the ground clearance), a narrower cabin on top of it, set back a little,
and four wheels inside the footprint that touch the ground. The union's tight
bounding box is exactly ``length x width x height`` with its bottom at z = 0,
so a ground-truth label box is the tight box of the whole rendered car.
"""

from __future__ import annotations

import numpy as np

PART_NAMES: tuple[str, ...] = (
    "body",
    "cabin",
    "wheel_front_left",
    "wheel_front_right",
    "wheel_rear_left",
    "wheel_rear_right",
)
"""Order of the parts along the ``P`` axis of :func:`car_parts`."""

_MAX_WHEEL_RADIUS_M = 0.35
# Fractions of the car's size; chosen so that any positive size gives a valid,
# car-like shape (wheels inside the footprint, body above the wheels' bottom).
_WHEEL_RADIUS_OF_HEIGHT = 0.25
_WHEEL_HALF_WIDTH_OF_WIDTH = 0.06
_AXLE_X_OF_LENGTH = 0.3
_CLEARANCE_OF_WHEEL_RADIUS = 0.5
_BODY_TOP_OF_HEIGHT = 0.55
_CABIN_LENGTH_OF_LENGTH = 0.5
_CABIN_SETBACK_OF_LENGTH = 0.05
_CABIN_WIDTH_OF_WIDTH = 0.88


def car_parts(
    length_m: float | np.ndarray, width_m: float | np.ndarray, height_m: float | np.ndarray
) -> np.ndarray:
    """Boxes that make up a car of the given size.

    Sizes broadcast against each other. Returns ``(..., P, 2, 3)`` with
    ``P = len(PART_NAMES)``: ``[..., p, 0]`` the centre of part ``p`` and
    ``[..., p, 1]`` its half extents, both in the vehicle frame (metres).
    Raises ``ValueError`` for a size that is not finite and > 0.
    """
    sizes = np.broadcast_arrays(
        np.asarray(length_m, dtype=np.float64),
        np.asarray(width_m, dtype=np.float64),
        np.asarray(height_m, dtype=np.float64),
    )
    for name, value in zip(("length_m", "width_m", "height_m"), sizes, strict=True):
        if not np.all(np.isfinite(value) & (value > 0)):
            raise ValueError(f"car_parts: {name} must be finite and > 0, got {value}")
    length, width, height = sizes
    zero = np.zeros_like(length)

    radius = np.minimum(_MAX_WHEEL_RADIUS_M, _WHEEL_RADIUS_OF_HEIGHT * height)
    # Keep the wheels inside the footprint along x as well.
    radius = np.minimum(radius, (0.5 - _AXLE_X_OF_LENGTH) * length)
    wheel_half_width = _WHEEL_HALF_WIDTH_OF_WIDTH * width
    clearance = _CLEARANCE_OF_WHEEL_RADIUS * radius
    body_top = _BODY_TOP_OF_HEIGHT * height

    def part(cx, cy, cz, hx, hy, hz) -> np.ndarray:
        return np.stack([np.stack([cx, cy, cz], -1), np.stack([hx, hy, hz], -1)], -2)

    body = part(
        zero,
        zero,
        0.5 * (clearance + body_top),
        0.5 * length,
        0.5 * width,
        0.5 * (body_top - clearance),
    )
    cabin = part(
        zero - _CABIN_SETBACK_OF_LENGTH * length,
        zero,
        0.5 * (body_top + height),
        0.5 * _CABIN_LENGTH_OF_LENGTH * length,
        0.5 * _CABIN_WIDTH_OF_WIDTH * width,
        0.5 * (height - body_top),
    )
    axle_x = _AXLE_X_OF_LENGTH * length
    wheel_y = 0.5 * width - wheel_half_width
    wheels = [
        part(sx * axle_x, sy * wheel_y, radius, radius, wheel_half_width, radius)
        for sx, sy in ((1, 1), (1, -1), (-1, 1), (-1, -1))
    ]
    parts = np.stack([body, cabin, *wheels], axis=-3)
    assert parts.shape[-3:] == (len(PART_NAMES), 2, 3)
    return parts


def bounding_box(parts: np.ndarray) -> np.ndarray:
    """(..., P, 2, 3) parts -> (..., 2, 3) ``[min corner, max corner]`` of their union."""
    parts = np.asarray(parts, dtype=np.float64)
    low = (parts[..., 0, :] - parts[..., 1, :]).min(axis=-2)
    high = (parts[..., 0, :] + parts[..., 1, :]).max(axis=-2)
    return np.stack([low, high], axis=-2)
