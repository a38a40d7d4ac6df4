"""Sensor degradation: weather and faults applied to camera and LiDAR outputs.

Degradation acts on what the sensors deliver (the RGB image and the LiDAR
returns), never on ground truth: labels, the id mask and the traffic state are
left alone, so a detector is scored against the true scene.

Presets (``WEATHER_PRESETS``, plus ``"mix"``), each with a severity in [0, 1]:

==================  ===================================  ======================================
preset              camera                               LiDAR
==================  ===================================  ======================================
``clear``           unchanged                            unchanged
``fog``             Koschmieder attenuation by depth     two-way range loss, near backscatter
``night``           darkening, gamma, gain-driven noise  small range / intensity jitter
``rain``            haze, streaks, lens droplets, noise  dropout, range jitter, wet intensity
``camera_failure``  blackout or frozen frame             unchanged
``lidar_dropout``   unchanged                            lost rings or a lost azimuth sector
``mix``             one of the six, drawn per episode    (same draw)
==================  ===================================  ======================================

Fog follows Koschmieder's law: with extinction coefficient ``beta`` (1/m), a
pixel at depth ``d`` (metres along the optical axis) has transmission
``t = exp(-beta d)`` and becomes ``I = I0 t + A (1 - t)`` with ``A`` the
airlight. ``beta = severity * ln(1 / 0.02) / V1`` where ``V1 =
FOG_VISIBILITY_AT_FULL_SEVERITY_M`` = 40 m, so the meteorological visibility
(2 % contrast threshold) is ``V1 / severity``: 400 m at 0.1, 80 m at 0.5,
40 m at 1. A LiDAR return at range ``r`` survives with probability
``exp(-2 beta r)`` (two-way extinction) and its intensity is scaled by the same
factor; a fixed fraction of the lost returns come back instead as backscatter
from the fog a few metres in front of the sensor, on the same ray and ring.

Every effect is a pure function of arrays, a severity and (where random) an
``np.random.Generator``; each returns fresh arrays and is the bitwise identity
at severity 0. :class:`Degradation` holds the per-episode state (the preset
drawn by ``"mix"``, the failure mode, the frozen frame, the lost rings).

Spurious returns carry ``vehicle_id == SPURIOUS_VEHICLE_ID`` (-1) and
``spurious == True``; a kept return keeps its id, beam and (unless jittered)
its coordinates.
"""

from __future__ import annotations

import functools
import math
import numbers
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

WEATHER_PRESETS: tuple[str, ...] = (
    "clear",
    "fog",
    "night",
    "rain",
    "camera_failure",
    "lidar_dropout",
)
"""The presets a frame can be degraded with."""

MIX = "mix"
"""Draws one of ``WEATHER_PRESETS`` per episode (weights ``DegradationConfig.mix_weights``)."""

PRESET_NAMES: tuple[str, ...] = (*WEATHER_PRESETS, MIX)
"""Every name ``DegradationConfig.preset`` accepts."""

UNIFORM_MIX: tuple[float, ...] = (1.0,) * len(WEATHER_PRESETS)
"""The default ``mix_weights``: every preset equally likely."""

SCHEDULE_KINDS: tuple[str, ...] = ("constant", "ramp", "step", "sine")

CAMERA_FAILURE_MODES: tuple[str, ...] = ("blackout", "frozen")
LIDAR_DROPOUT_MODES: tuple[str, ...] = ("rings", "sector")

SPURIOUS_VEHICLE_ID = -1
"""``vehicle_id`` of a return that hit no object (fog backscatter)."""

# --- fog -------------------------------------------------------------------
FOG_VISIBILITY_AT_FULL_SEVERITY_M = 40.0
"""Meteorological visibility at severity 1 (dense fog)."""
KOSCHMIEDER_LN_CONTRAST = math.log(1.0 / 0.02)
"""``-ln(0.02)``: visibility is where contrast falls to the 2 % threshold."""
FOG_AIRLIGHT_DN = 200.0
"""Airlight ``A`` (8-bit level, every channel): fog at infinite depth, a light grey."""
FOG_CLUTTER_FRACTION = 0.1
"""Fraction of fog-lost returns that come back as near backscatter."""
FOG_CLUTTER_MIN_RANGE_M = 1.0
FOG_CLUTTER_MEAN_EXTRA_M = 2.0
"""Backscatter lies at ``min + Exp(mean)`` metres, never beyond the lost return."""
FOG_CLUTTER_MAX_INTENSITY = 0.1

# --- night -----------------------------------------------------------------
NIGHT_DARKENING = 0.75
"""Brightness lost at severity 1 after the camera's own gain (fraction)."""
NIGHT_GAMMA_RISE = 1.0
"""Exponent added to the tone curve at severity 1 (shadows crushed)."""
NIGHT_EXTRA_GAIN = 15.0
"""Analog gain above daytime at severity 1 (multiples of the base gain)."""
NIGHT_SHOT_DN = 0.1
"""Shot-noise variance per DN of signal per unit of extra gain (DN)."""
NIGHT_READ_DN = 0.5
"""Read-noise std per unit of extra gain (DN)."""
NIGHT_LIDAR_RANGE_STD_M = 0.02
NIGHT_LIDAR_INTENSITY_STD = 0.02

# --- rain ------------------------------------------------------------------
RAIN_HAZE = 0.2
"""Contrast lost toward ``RAIN_SKY_GREY`` at severity 1 (overcast, spray)."""
RAIN_SKY_GREY = 150.0
RAIN_NOISE_DN = 3.0
RAIN_STREAK_DENSITY = 2e-3
"""Expected streaks per pixel at severity 1."""
RAIN_STREAK_LENGTH_FRAC = 0.08
"""Streak length as a fraction of the image height."""
RAIN_STREAK_SLANT = 0.25
"""Horizontal pixels per vertical pixel (wind)."""
RAIN_STREAK_ALPHA = 0.4
RAIN_STREAK_GREY = 230.0
RAIN_DROPLETS_AT_FULL = 8.0
"""Expected lens droplets per frame at severity 1."""
RAIN_DROPLET_RADIUS_FRAC = (0.03, 0.08)
"""Droplet radius range as a fraction of the image height."""
RAIN_LIDAR_DROPOUT = 0.3
"""Probability of losing a return at severity 1."""
RAIN_LIDAR_RANGE_STD_M = 0.05
RAIN_LIDAR_WET_INTENSITY_LOSS = 0.3

_UNIT_TRIANGULAR_STD = math.sqrt(2.0 * (256.0**2 - 1.0) / 12.0)


class DegradedScan(NamedTuple):
    """One LiDAR sweep in the LiDAR frame (x forward, y left, z up).

    ``points`` (N, 4) float32 ``x, y, z`` metres and intensity in [0, 1];
    ``beam`` (N,) int16 ring index (0 = top beam); ``vehicle_id`` (N,) int32
    ground-truth id of the object hit; ``spurious`` (N,) bool, true for a
    return that degradation invented.
    """

    points: np.ndarray
    beam: np.ndarray
    vehicle_id: np.ndarray
    spurious: np.ndarray

    def select(self, index: np.ndarray) -> DegradedScan:
        """Rows picked by a boolean mask or an integer index (fresh arrays)."""
        rows = np.flatnonzero(index) if index.dtype == bool else index
        return DegradedScan(
            np.take(self.points, rows, axis=0),
            np.take(self.beam, rows),
            np.take(self.vehicle_id, rows),
            np.take(self.spurious, rows),
        )

    def copy(self) -> DegradedScan:
        return DegradedScan(
            self.points.copy(), self.beam.copy(), self.vehicle_id.copy(), self.spurious.copy()
        )


def make_scan(
    points: np.ndarray,
    beam: np.ndarray,
    vehicle_id: np.ndarray,
    spurious: np.ndarray | None = None,
) -> DegradedScan:
    """Validate sensor arrays into a :class:`DegradedScan` (dtypes as documented there).

    Raises ValueError naming the field when a shape, dtype or value is wrong.
    Arrays already in the documented dtypes are not copied.
    """
    points_arr = np.asarray(points)
    if points_arr.ndim != 2 or points_arr.shape[1] != 4:
        raise ValueError(f"points must have shape (N, 4), got {points_arr.shape}")
    if not np.issubdtype(points_arr.dtype, np.floating):
        raise ValueError(f"points must be floating point, got {points_arr.dtype}")
    points_arr = points_arr.astype(np.float32, copy=False)
    if not np.isfinite(points_arr).all():
        raise ValueError("points must be finite")
    n = points_arr.shape[0]
    beam_arr = np.asarray(beam)
    if beam_arr.shape != (n,) or not np.issubdtype(beam_arr.dtype, np.integer):
        raise ValueError(
            f"beam must be an integer array of shape ({n},), got {beam_arr.shape} {beam_arr.dtype}"
        )
    if n and (beam_arr.min() < 0 or beam_arr.max() > np.iinfo(np.int16).max):
        raise ValueError(f"beam must lie in [0, {np.iinfo(np.int16).max}]")
    ids = np.asarray(vehicle_id)
    if ids.shape != (n,) or not np.issubdtype(ids.dtype, np.integer):
        raise ValueError(
            f"vehicle_id must be an integer array of shape ({n},), got {ids.shape} {ids.dtype}"
        )
    if spurious is None:
        spurious_arr = np.zeros(n, dtype=bool)
    else:
        spurious_arr = np.asarray(spurious, dtype=bool)
        if spurious_arr.shape != (n,):
            raise ValueError(f"spurious must have shape ({n},), got {spurious_arr.shape}")
    return DegradedScan(
        points_arr,
        beam_arr.astype(np.int16, copy=False),
        ids.astype(np.int32, copy=False),
        spurious_arr,
    )


def _check_severity(severity: float) -> float:
    value = float(severity)
    if not (0.0 <= value <= 1.0):
        raise ValueError(f"severity must lie in [0, 1], got {severity}")
    return value


def unit_noise(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Zero-mean, unit-variance float32 noise of ``shape``.

    The sum of two independent uniform bytes, centred and scaled: a triangular
    law on (-2.45, 2.45) standard deviations. It stands in for Gaussian sensor
    noise because it is several times cheaper than ``standard_normal`` and the image is
    quantised to 8 bits anyway.
    """
    n = math.prod(shape)
    raw = _random_bytes(rng, 2 * n)
    # Integer sum first: one float conversion instead of two.
    triangular = raw[:n].astype(np.int16)
    triangular += raw[n : 2 * n]
    triangular -= 255
    noise = triangular.astype(np.float32)
    noise *= np.float32(1.0 / _UNIT_TRIANGULAR_STD)
    return noise.reshape(shape)


def _random_bytes(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n,) uniform uint8 from whole 64-bit draws (8 bytes per draw, not 1)."""
    words = rng.integers(
        0, np.iinfo(np.uint64).max, size=(n + 7) // 8, dtype=np.uint64, endpoint=True
    )
    return words.view(np.uint8)[:n]


def tone_noise_table(mean_dn: np.ndarray, std_dn: np.ndarray) -> np.ndarray:
    """Output levels of ``noisy_tone_map``: (256 * 511,) uint8, read-only.

    Entry ``v * 511 + k`` is ``round(clip(mean_dn[v] + std_dn[v] (k - 255) /
    sigma, 0, 255))`` with ``sigma`` the std of a sum of two uniform bytes.
    """
    offsets = (np.arange(511, dtype=np.float32) - 255.0) / np.float32(_UNIT_TRIANGULAR_STD)
    table = np.asarray(mean_dn, np.float32)[:, None] + np.asarray(std_dn, np.float32)[:, None] * (
        offsets
    )
    flat = _to_uint8(table).reshape(-1)
    flat.setflags(write=False)
    return flat


def noisy_tone_map(rgb: np.ndarray, table: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Per-level tone curve plus level-dependent noise, in one table look-up.

    ``rgb`` (H, W, 3) uint8; ``table`` from ``tone_noise_table(mean_dn,
    std_dn)``. Returns ``round(clip(mean_dn[v] + std_dn[v] n, 0, 255))`` as
    uint8, ``n`` independent unit-variance triangular noise (as ``unit_noise``)
    per pixel and channel. The noise is a sum of two uniform bytes, so the
    output takes 256 x 511 values: looking them up replaces float arithmetic
    over the image.
    """
    n = rgb.size
    raw = _random_bytes(rng, 2 * n)
    pair = raw[:n].astype(np.uint16)
    pair += raw[n:]
    index = rgb.reshape(-1).astype(np.int32)
    index *= 511
    index += pair
    return np.take(table, index).reshape(rgb.shape)


@functools.lru_cache(maxsize=32)
def _night_table(severity: float) -> np.ndarray:
    return tone_noise_table(*night_tone_curve(severity))


@functools.lru_cache(maxsize=32)
def _rain_table(severity: float) -> np.ndarray:
    haze = RAIN_HAZE * severity
    mean = np.arange(256, dtype=np.float32) * (1.0 - haze) + haze * RAIN_SKY_GREY
    return tone_noise_table(mean, np.full(256, RAIN_NOISE_DN * severity, np.float32))


def _to_uint8(image: np.ndarray) -> np.ndarray:
    """Round a float scratch image to uint8 levels (``image`` is overwritten)."""
    np.rint(image, out=image)
    np.clip(image, 0.0, 255.0, out=image)
    return image.astype(np.uint8)


def _ranges_m(points: np.ndarray) -> np.ndarray:
    """(N, 4) points -> (N,) range from the LiDAR origin, metres (float32)."""
    squared = points * points
    return np.sqrt(squared[:, 0] + squared[:, 1] + squared[:, 2])


# --- fog -------------------------------------------------------------------


def fog_extinction_per_m(
    severity: float, visibility_at_full_m: float = FOG_VISIBILITY_AT_FULL_SEVERITY_M
) -> float:
    """Extinction coefficient ``beta`` (1/m) of fog at ``severity``.

    ``beta = severity * ln(1/0.02) / visibility_at_full_m``: linear in
    severity, so visibility ``visibility_at_full_m / severity`` (infinite at 0).
    """
    s = _check_severity(severity)
    if not visibility_at_full_m > 0:
        raise ValueError(f"visibility_at_full_m must be > 0, got {visibility_at_full_m}")
    return s * KOSCHMIEDER_LN_CONTRAST / visibility_at_full_m


def fog_camera(
    rgb: np.ndarray,
    depth_m: np.ndarray,
    severity: float,
    airlight_dn: float = FOG_AIRLIGHT_DN,
) -> np.ndarray:
    """Koschmieder fog: ``I = I0 t + A (1 - t)``, ``t = exp(-beta depth_m)``.

    ``rgb`` (H, W, 3) uint8, ``depth_m`` (H, W) metres along the optical axis
    (sky at the far plane, which fog turns to airlight). Returns a new (H, W, 3)
    uint8 image, rounded to the nearest level. Deterministic.
    """
    beta = fog_extinction_per_m(severity)
    if beta == 0.0:
        return rgb.copy()
    transmission = np.exp(np.float32(-beta) * depth_m.astype(np.float32, copy=False))
    # Interleaved to the image's layout: broadcasting over a trailing axis of 3
    # runs numpy's inner loop 3 elements at a time, several times slower.
    transmission = np.repeat(transmission, 3).reshape(rgb.shape)
    airlight = np.float32(airlight_dn)
    out = rgb.astype(np.float32)
    out -= airlight
    out *= transmission
    # A convex blend of levels in [0, 255] needs no clip; + 0.5 then truncation
    # rounds (half up), one pass fewer than rint.
    out += airlight + np.float32(0.5)
    return out.astype(np.uint8)


def fog_lidar(scan: DegradedScan, severity: float, rng: np.random.Generator) -> DegradedScan:
    """Fog on a LiDAR sweep: two-way range loss plus near backscatter.

    A return at range ``r`` is kept with probability ``T = exp(-2 beta r)`` and
    its intensity is multiplied by ``T``. Each lost return comes back with
    probability ``FOG_CLUTTER_FRACTION`` as a spurious return on the same ray
    and ring at ``FOG_CLUTTER_MIN_RANGE_M + Exp(FOG_CLUTTER_MEAN_EXTRA_M)``
    metres (at most ``r``), intensity uniform in [0, FOG_CLUTTER_MAX_INTENSITY],
    ``vehicle_id = -1``. Kept returns come first, in input order, then the
    clutter. With one generator state, the kept set shrinks and the total count
    never grows as severity rises (the same uniforms decide every return).
    """
    beta = fog_extinction_per_m(severity)
    if beta == 0.0:
        return scan.copy()
    n = scan.points.shape[0]
    ranges = _ranges_m(scan.points)
    transmission = np.exp(np.float32(-2.0 * beta) * ranges)
    keep = rng.random(n, dtype=np.float32) < transmission
    clutter = ~keep & (rng.random(n, dtype=np.float32) < FOG_CLUTTER_FRACTION)

    kept_index = np.flatnonzero(keep)
    kept = scan.select(kept_index)
    kept.points[:, 3] *= transmission[kept_index]

    m = int(np.count_nonzero(clutter))
    ray_range = ranges[clutter]
    near = FOG_CLUTTER_MIN_RANGE_M + rng.exponential(FOG_CLUTTER_MEAN_EXTRA_M, m)
    near = np.minimum(near.astype(np.float32), ray_range)
    clutter_points = np.empty((m, 4), dtype=np.float32)
    clutter_points[:, :3] = scan.points[clutter, :3] * (near / np.maximum(ray_range, 1e-6))[:, None]
    clutter_points[:, 3] = rng.random(m, dtype=np.float32) * np.float32(FOG_CLUTTER_MAX_INTENSITY)
    return DegradedScan(
        np.concatenate([kept.points, clutter_points]),
        np.concatenate([kept.beam, scan.beam[clutter]]),
        np.concatenate([kept.vehicle_id, np.full(m, SPURIOUS_VEHICLE_ID, dtype=np.int32)]),
        np.concatenate([kept.spurious, np.ones(m, dtype=bool)]),
    )


# --- night -----------------------------------------------------------------


def night_tone_curve(severity: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-level night response: ``(mean, std)``, each (256,) float32 in DN.

    ``mean[v] = 255 (1 - NIGHT_DARKENING s) (v / 255) ** (1 + NIGHT_GAMMA_RISE s)``;
    with extra analog gain ``g = NIGHT_EXTRA_GAIN s`` the noise added above the
    daytime level has variance ``NIGHT_SHOT_DN g mean + (NIGHT_READ_DN g) ** 2``
    (shot noise grows with signal and gain, read noise with gain).
    """
    s = _check_severity(severity)
    levels = np.arange(256, dtype=np.float64) / 255.0
    mean = 255.0 * (1.0 - NIGHT_DARKENING * s) * levels ** (1.0 + NIGHT_GAMMA_RISE * s)
    gain = NIGHT_EXTRA_GAIN * s
    std = np.sqrt(NIGHT_SHOT_DN * gain * mean + (NIGHT_READ_DN * gain) ** 2)
    return mean.astype(np.float32), std.astype(np.float32)


def night_camera(rgb: np.ndarray, severity: float, rng: np.random.Generator) -> np.ndarray:
    """Night: darkening and gamma (``night_tone_curve``) plus gain-driven noise.

    ``rgb`` (H, W, 3) uint8 -> new (H, W, 3) uint8; noise is independent per
    pixel and channel (``unit_noise``).
    """
    s = _check_severity(severity)
    if s == 0.0:
        return rgb.copy()
    return noisy_tone_map(rgb, _night_table(s), rng)


def _jitter_range(points: np.ndarray, range_std_m: float, rng: np.random.Generator) -> np.ndarray:
    """Move each point along its ray by noise of ``range_std_m`` metres (in place)."""
    ranges = _ranges_m(points)
    jitter = unit_noise(rng, (points.shape[0],)) * np.float32(range_std_m)
    scale = np.maximum(ranges + jitter, 0.0) / np.maximum(ranges, 1e-6)
    # Column by column: a (N, 3) *= (N, 1) broadcast runs 3 elements per inner loop.
    for axis in range(3):
        points[:, axis] *= scale
    return points


def night_lidar(scan: DegradedScan, severity: float, rng: np.random.Generator) -> DegradedScan:
    """Night on a LiDAR sweep (an active sensor, so only a little noise).

    Range jitter of ``NIGHT_LIDAR_RANGE_STD_M s`` metres along each ray and
    intensity noise of ``NIGHT_LIDAR_INTENSITY_STD s``, clipped to [0, 1]. No
    return is lost or added.
    """
    s = _check_severity(severity)
    if s == 0.0:
        return scan.copy()
    out = scan.copy()
    _jitter_range(out.points, NIGHT_LIDAR_RANGE_STD_M * s, rng)
    intensity = out.points[:, 3] + unit_noise(rng, (len(out.points),)) * np.float32(
        NIGHT_LIDAR_INTENSITY_STD * s
    )
    out.points[:, 3] = np.clip(intensity, 0.0, 1.0)
    return out


# --- rain ------------------------------------------------------------------


def rain_camera(rgb: np.ndarray, severity: float, rng: np.random.Generator) -> np.ndarray:
    """Rain: haze toward grey, falling streaks, lens droplets and sensor noise.

    ``rgb`` (H, W, 3) uint8 -> new uint8 image. Streaks (``Poisson(
    RAIN_STREAK_DENSITY s H W)``) are slanted segments of
    ``RAIN_STREAK_LENGTH_FRAC H`` pixels blended toward a light grey; droplets
    (``Poisson(RAIN_DROPLETS_AT_FULL s)``) are discs whose pixels take the
    disc's mean colour, brightened, as an out-of-focus drop on the lens does.
    """
    s = _check_severity(severity)
    if s == 0.0:
        return rgb.copy()
    h, w = rgb.shape[:2]
    img = rgb.copy()

    n_streaks = int(rng.poisson(RAIN_STREAK_DENSITY * s * h * w))
    length = max(2, round(RAIN_STREAK_LENGTH_FRAC * h))
    steps = np.arange(length)
    ys = rng.integers(0, h, n_streaks)[:, None] + steps
    xs = rng.integers(0, w, n_streaks)[:, None] + np.rint(RAIN_STREAK_SLANT * steps).astype(int)
    inside = (ys < h) & (xs < w)
    ys, xs = ys[inside], xs[inside]
    img[ys, xs] = _to_uint8(
        img[ys, xs] * np.float32(1.0 - RAIN_STREAK_ALPHA)
        + np.float32(RAIN_STREAK_ALPHA * RAIN_STREAK_GREY)
    )

    n_drops = int(rng.poisson(RAIN_DROPLETS_AT_FULL * s))
    centres = rng.random((n_drops, 2)) * (h, w)
    radii = h * rng.uniform(*RAIN_DROPLET_RADIUS_FRAC, size=n_drops)
    if n_drops:
        # Every droplet on one grid of offsets up to the largest radius, so the
        # discs are gathered, averaged and written in a few array operations.
        reach = int(np.ceil(radii.max()))
        offsets = np.arange(-reach, reach + 1)
        dy, dx = (g.reshape(-1) for g in np.meshgrid(offsets, offsets, indexing="ij"))
        ys = np.rint(centres[:, :1]).astype(int) + dy  # (D, G)
        xs = np.rint(centres[:, 1:]).astype(int) + dx
        disc = (dy**2 + dx**2 <= radii[:, None] ** 2) & (ys >= 0) & (ys < h) & (xs >= 0) & (xs < w)
        ys, xs = np.where(disc, ys, 0), np.where(disc, xs, 0)
        values = img[ys, xs].astype(np.float32)  # (D, G, 3)
        weight = disc[..., None].astype(np.float32)
        count = np.maximum(weight.sum(axis=1, keepdims=True), 1.0)
        mean = (values * weight).sum(axis=1, keepdims=True) / count
        blurred = _to_uint8(0.3 * values + 0.7 * (mean + 15.0))
        img[ys[disc], xs[disc]] = blurred[disc]

    # Haze and noise last, in one table pass over the image.
    return noisy_tone_map(img, _rain_table(s), rng)


def rain_lidar(scan: DegradedScan, severity: float, rng: np.random.Generator) -> DegradedScan:
    """Rain on a LiDAR sweep: random dropout, range jitter, wet-surface intensity.

    Each return is lost with probability ``RAIN_LIDAR_DROPOUT s``; survivors
    move along their ray by noise of ``RAIN_LIDAR_RANGE_STD_M s`` metres and
    their intensity is scaled by ``1 - RAIN_LIDAR_WET_INTENSITY_LOSS s``.
    """
    s = _check_severity(severity)
    if s == 0.0:
        return scan.copy()
    keep = rng.random(len(scan.points)) >= RAIN_LIDAR_DROPOUT * s
    out = scan.select(keep)
    _jitter_range(out.points, RAIN_LIDAR_RANGE_STD_M * s, rng)
    out.points[:, 3] *= np.float32(1.0 - RAIN_LIDAR_WET_INTENSITY_LOSS * s)
    return out


# --- faults ----------------------------------------------------------------


def camera_failure(
    rgb: np.ndarray,
    previous_rgb: np.ndarray | None,
    severity: float,
    rng: np.random.Generator,
    mode: str,
) -> np.ndarray:
    """Camera fault: the frame is lost with probability ``severity`` this step.

    A lost frame is black (``mode="blackout"``) or the previously delivered
    frame held (``mode="frozen"``; with no previous frame, the current one is
    delivered and becomes the frame that freezes). Returns a new uint8 array.
    """
    s = _check_severity(severity)
    if mode not in CAMERA_FAILURE_MODES:
        raise ValueError(f"mode must be one of {CAMERA_FAILURE_MODES}, got {mode!r}")
    if s == 0.0 or not rng.random() < s:
        return rgb.copy()
    if mode == "blackout":
        return np.zeros_like(rgb)
    if previous_rgb is None:
        return rgb.copy()
    if previous_rgb.shape != rgb.shape:
        raise ValueError(
            f"previous_rgb must have the shape of rgb {rgb.shape}, got {previous_rgb.shape}"
        )
    return previous_rgb.copy()


def lidar_ring_dropout(
    scan: DegradedScan, severity: float, beam_uniforms: np.ndarray
) -> DegradedScan:
    """Lose whole rings: ring ``b`` is gone when ``beam_uniforms[b] < severity``.

    ``beam_uniforms`` (B,) per-ring uniforms in [0, 1), drawn once per episode,
    so the lost rings persist and nest as severity rises; B must exceed the
    largest beam index.
    """
    s = _check_severity(severity)
    if s == 0.0:
        return scan.copy()
    if len(scan.beam) and scan.beam.max() >= len(beam_uniforms):
        raise ValueError(
            f"beam_uniforms has {len(beam_uniforms)} rings, beam index {scan.beam.max()} seen"
        )
    return scan.select(beam_uniforms[scan.beam] >= s)


def lidar_sector_dropout(scan: DegradedScan, severity: float, centre_rad: float) -> DegradedScan:
    """Lose an azimuth sector of width ``2 pi severity`` centred on ``centre_rad``.

    Azimuth is ``atan2(y, x)`` in the LiDAR frame (0 ahead, positive to the
    left); at severity 1 the whole sweep is lost. A point is in the sector when
    the angle between its ``(x, y)`` and the centre direction is at most
    ``pi severity``, tested by cosine (no ``atan2``, the slowest step otherwise);
    a point on the z axis has no azimuth and counts as inside.
    """
    s = _check_severity(severity)
    if s == 0.0:
        return scan.copy()
    if s == 1.0:
        return scan.select(np.zeros(len(scan.points), dtype=bool))
    x, y = scan.points[:, 0], scan.points[:, 1]
    along = x * np.float32(math.cos(centre_rad)) + y * np.float32(math.sin(centre_rad))
    inside = along >= np.float32(math.cos(math.pi * s)) * np.sqrt(x * x + y * y)
    return scan.select(~inside)


# --- configuration ---------------------------------------------------------


def _is_real(value: object) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def _check_unit_interval(name: str, value: float) -> None:
    if not (_is_real(value) and 0.0 <= value <= 1.0):
        raise ValueError(f"{name} must lie in [0, 1], got {value!r}")


def _check_time(t_s: float) -> float:
    t = float(t_s)
    if not (0.0 <= t < math.inf):
        raise ValueError(f"t_s must be a finite time >= 0, got {t_s!r}")
    return t


@dataclass(frozen=True)
class SeveritySchedule:
    """Severity over an episode's time ``t_s`` (seconds since reset).

    - ``constant``: ``start``.
    - ``ramp``: linear from ``start`` at 0 to ``end`` at ``duration_s``, then ``end``.
    - ``step``: ``start`` before ``duration_s``, ``end`` from then on.
    - ``sine``: ``start + (end - start) (1 - cos(2 pi t / period_s)) / 2``:
      ``start`` at 0, ``end`` at half a period.
    """

    kind: str = "constant"
    """One of ``SCHEDULE_KINDS``."""
    start: float = 0.0
    """Severity at ``t_s = 0``, in [0, 1]."""
    end: float = 1.0
    """Severity the schedule moves to, in [0, 1] (unused by ``constant``)."""
    duration_s: float = 10.0
    """Ramp length or step time, seconds, > 0."""
    period_s: float = 20.0
    """Period of ``sine``, seconds, > 0."""

    def __post_init__(self) -> None:
        if self.kind not in SCHEDULE_KINDS:
            raise ValueError(f"kind must be one of {SCHEDULE_KINDS}, got {self.kind!r}")
        _check_unit_interval("start", self.start)
        _check_unit_interval("end", self.end)
        for name in ("duration_s", "period_s"):
            value = getattr(self, name)
            if not (_is_real(value) and 0.0 < value < math.inf):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")

    def severity_at(self, t_s: float) -> float:
        """Severity at ``t_s`` seconds (>= 0), clipped into [0, 1]."""
        t = _check_time(t_s)
        if self.kind == "constant":
            value = self.start
        elif self.kind == "ramp":
            value = self.start + (self.end - self.start) * min(t / self.duration_s, 1.0)
        elif self.kind == "step":
            value = self.start if t < self.duration_s else self.end
        else:
            phase = 0.5 * (1.0 - math.cos(2.0 * math.pi * t / self.period_s))
            value = self.start + (self.end - self.start) * phase
        return min(max(value, 0.0), 1.0)


@dataclass(frozen=True)
class DegradationConfig:
    """Which degradation an episode's sensors get.

    Give either a constant ``severity`` or a ``schedule``, not both.
    """

    preset: str = "clear"
    """One of ``PRESET_NAMES``: a ``WEATHER_PRESETS`` name or ``"mix"``."""
    severity: float = 0.0
    """Constant severity in [0, 1] (0 = no effect); ignored when a schedule is given."""
    schedule: SeveritySchedule | None = None
    """Severity as a function of episode time, replacing ``severity``."""
    mix_weights: tuple[float, ...] = UNIFORM_MIX
    """Relative weights of ``WEATHER_PRESETS`` for ``"mix"`` (>= 0, not all 0)."""

    def __post_init__(self) -> None:
        if self.preset not in PRESET_NAMES:
            raise ValueError(f"preset must be one of {PRESET_NAMES}, got {self.preset!r}")
        _check_unit_interval("severity", self.severity)
        if self.schedule is not None:
            if not isinstance(self.schedule, SeveritySchedule):
                raise ValueError(
                    f"schedule must be a SeveritySchedule or None, got {type(self.schedule)}"
                )
            if self.severity != 0.0:
                raise ValueError("give either severity or schedule, not both")
        raw = self.mix_weights
        weights = tuple(raw) if isinstance(raw, (list, tuple)) else ()
        if len(weights) != len(WEATHER_PRESETS):
            raise ValueError(
                f"mix_weights must be a sequence of {len(WEATHER_PRESETS)} entries "
                f"(one per {WEATHER_PRESETS}), got {raw!r}"
            )
        if not all(_is_real(w) and 0.0 <= w < math.inf for w in weights) or sum(weights) <= 0:
            raise ValueError(f"mix_weights must be finite numbers >= 0, not all 0, got {raw!r}")
        object.__setattr__(self, "mix_weights", tuple(float(w) for w in weights))

    def severity_at(self, t_s: float) -> float:
        """Severity at ``t_s`` seconds (>= 0) into the episode."""
        if self.schedule is None:
            _check_time(t_s)
            return float(self.severity)
        return self.schedule.severity_at(t_s)


def checked_mix_weights(weights: object, weather: str, owner: str) -> tuple[float, ...]:
    """``weights`` as :class:`DegradationConfig` reads ``mix_weights``, for a config of
    ``owner`` (a class name, for the message) whose weather is ``weather``.

    Raises ``ConfigError`` naming ``<owner>.weather_mix_weights`` for weights that are
    not 6 finite numbers >= 0 (not all 0), or that are not uniform while the weather is
    a single preset rather than ``"mix"``.
    """
    from detector.errors import ConfigError

    field = f"{owner}.weather_mix_weights"
    try:
        checked = DegradationConfig(mix_weights=weights).mix_weights  # type: ignore[arg-type]
    except ValueError as error:
        raise ConfigError(f"{field}: {error}") from None
    if weather != MIX and checked != UNIFORM_MIX:
        raise ConfigError(f"{field} applies only to weather='mix', got weather={weather!r}")
    return checked


def draw_mix_preset(rng: np.random.Generator, weights: tuple[float, ...] = UNIFORM_MIX) -> str:
    """One of ``WEATHER_PRESETS`` with probability proportional to ``weights``."""
    p = np.asarray(weights, dtype=np.float64)
    return WEATHER_PRESETS[int(rng.choice(len(WEATHER_PRESETS), p=p / p.sum()))]


# --- the per-episode object --------------------------------------------------


@dataclass(frozen=True)
class DegradedSensors:
    """Sensor outputs after degradation (fresh arrays).

    ``rgb`` (H, W, 3) uint8; ``points`` (N', 4) float32 in the LiDAR frame;
    ``beam`` (N',) int16; ``vehicle_id`` (N',) int32 (-1 for spurious returns);
    ``preset`` the preset applied (the draw, under ``"mix"``); ``severity`` the
    severity at this step; ``spurious`` (N',) bool, true for invented returns.
    """

    rgb: np.ndarray
    points: np.ndarray
    beam: np.ndarray
    vehicle_id: np.ndarray
    preset: str
    severity: float
    spurious: np.ndarray


class Degradation:
    """Degradation of one episode's sensor stream.

    ``reset(rng)`` starts an episode: it takes one draw from ``rng`` to seed the
    episode's own generator, so that the caller's other random streams do not
    depend on how much noise the sensors use; from that seed it draws the
    preset (under ``"mix"``), the camera-failure mode (blackout / frozen), the
    LiDAR-dropout mode (rings / sector), the sector's centre and the lost rings.
    ``apply`` then degrades each step's sensor outputs. Same seed, same calls
    -> identical bytes.
    """

    def __init__(self, config: DegradationConfig) -> None:
        if not isinstance(config, DegradationConfig):
            raise ValueError(f"config must be a DegradationConfig, got {type(config)}")
        self.config = config
        self._rng: np.random.Generator | None = None
        self._preset = ""
        self.camera_failure_mode = ""
        self.lidar_dropout_mode = ""
        self.sector_centre_rad = 0.0
        self._beam_rng: np.random.Generator | None = None
        self._beam_uniforms = np.zeros(0)
        self._previous_rgb: np.ndarray | None = None

    def reset(self, rng: np.random.Generator) -> str:
        """Start an episode; returns the preset it runs under."""
        if not isinstance(rng, np.random.Generator):
            raise ValueError(f"rng must be a numpy Generator, got {type(rng)}")
        episode = np.random.default_rng(int(rng.integers(0, 2**63 - 1)))
        # Every draw is taken whatever the preset, so one seed gives the same
        # episode layout under any configuration.
        drawn = draw_mix_preset(episode, self.config.mix_weights)
        self._preset = drawn if self.config.preset == MIX else self.config.preset
        self.camera_failure_mode = CAMERA_FAILURE_MODES[int(episode.integers(2))]
        self.lidar_dropout_mode = LIDAR_DROPOUT_MODES[int(episode.integers(2))]
        self.sector_centre_rad = float(episode.uniform(-np.pi, np.pi))
        self._beam_rng = np.random.default_rng(int(episode.integers(0, 2**63 - 1)))
        self._beam_uniforms = np.zeros(0)
        self._previous_rgb = None
        self._rng = episode
        return self._preset

    @property
    def preset(self) -> str:
        """The preset of the current episode (after ``reset``)."""
        if self._rng is None:
            raise RuntimeError("call reset(rng) before reading the preset")
        return self._preset

    def _ring_uniforms(self, n_rings: int) -> np.ndarray:
        # Sequential draws from one stream: ring b's uniform does not depend on
        # how many rings earlier sweeps showed.
        assert self._beam_rng is not None
        missing = n_rings - len(self._beam_uniforms)
        if missing > 0:
            self._beam_uniforms = np.concatenate(
                [self._beam_uniforms, self._beam_rng.random(missing)]
            )
        return self._beam_uniforms

    def apply(
        self,
        rgb: np.ndarray,
        depth_m: np.ndarray,
        points: np.ndarray,
        beam: np.ndarray,
        vehicle_id: np.ndarray,
        t_s: float = 0.0,
    ) -> DegradedSensors:
        """Degrade one step's sensor outputs at episode time ``t_s`` seconds.

        ``rgb`` (H, W, 3) uint8; ``depth_m`` (H, W) metres along the optical
        axis; ``points`` (N, 4) float32 LiDAR frame; ``beam`` (N,) ring index;
        ``vehicle_id`` (N,) ground-truth ids. Inputs are never modified.
        """
        if self._rng is None:
            raise RuntimeError("call reset(rng) before apply")
        rgb_arr = np.asarray(rgb)
        if rgb_arr.ndim != 3 or rgb_arr.shape[2] != 3 or rgb_arr.dtype != np.uint8:
            raise ValueError(f"rgb must be (H, W, 3) uint8, got {rgb_arr.shape} {rgb_arr.dtype}")
        depth = np.asarray(depth_m)
        if depth.shape != rgb_arr.shape[:2] or not np.issubdtype(depth.dtype, np.floating):
            raise ValueError(
                f"depth_m must be a float array of shape {rgb_arr.shape[:2]}, "
                f"got {depth.shape} {depth.dtype}"
            )
        if not (np.isfinite(depth).all() and (depth >= 0).all()):
            raise ValueError("depth_m must be finite and >= 0")
        scan = make_scan(points, beam, vehicle_id)
        s = self.config.severity_at(t_s)
        rng = self._rng
        preset = self._preset

        if preset == "fog":
            image = fog_camera(rgb_arr, depth, s)
            out = fog_lidar(scan, s, rng)
        elif preset == "night":
            image = night_camera(rgb_arr, s, rng)
            out = night_lidar(scan, s, rng)
        elif preset == "rain":
            image = rain_camera(rgb_arr, s, rng)
            out = rain_lidar(scan, s, rng)
        elif preset == "camera_failure":
            image = camera_failure(rgb_arr, self._previous_rgb, s, rng, self.camera_failure_mode)
            out = scan.copy()
        elif preset == "lidar_dropout":
            image = rgb_arr.copy()
            if self.lidar_dropout_mode == "rings":
                n_rings = int(scan.beam.max()) + 1 if len(scan.beam) else 0
                out = lidar_ring_dropout(scan, s, self._ring_uniforms(n_rings))
            else:
                out = lidar_sector_dropout(scan, s, self.sector_centre_rad)
        else:
            assert preset == "clear", preset
            image = rgb_arr.copy()
            out = scan.copy()

        if preset == "camera_failure":
            # Held apart from the returned array, which the caller may modify.
            self._previous_rgb = image.copy()
        return DegradedSensors(
            rgb=image,
            points=out.points,
            beam=out.beam,
            vehicle_id=out.vehicle_id,
            preset=preset,
            severity=s,
            spurious=out.spurious,
        )
