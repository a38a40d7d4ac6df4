"""Argument types and error reporting shared by every ``mcff`` command group.

Each type is an argparse ``type=`` callable that raises
``argparse.ArgumentTypeError`` with the allowed range, so a bad value exits
with status 2 and a message naming the flag before any work starts. The
groups in ``detector``, ``mcff_gym`` and ``agents`` all import from here (the
bottom of the import chain).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

from detector.errors import DataError


def _number(text: str, kind: type, what: str) -> float:
    try:
        return kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}") from None


def positive_int(text: str) -> int:
    """An integer >= 1."""
    value = int(_number(text, int, "an integer >= 1"))
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {value}")
    return value


def non_negative_int(text: str) -> int:
    """An integer >= 0 (seeds, counts that may be zero)."""
    value = int(_number(text, int, "an integer >= 0"))
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be an integer >= 0, got {value}")
    return value


def probability(text: str) -> float:
    """A number in the open interval (0, 1), e.g. a miscoverage alpha."""
    value = _number(text, float, "a number in (0, 1)")
    if not 0.0 < value < 1.0:
        raise argparse.ArgumentTypeError(f"must lie in (0, 1), got {value}")
    return value


def unit_interval(text: str) -> float:
    """A number in the closed interval [0, 1]."""
    value = _number(text, float, "a number in [0, 1]")
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"must lie in [0, 1], got {value}")
    return value


def box_nms_iou(text: str) -> float | None:
    """``--proposal-box-nms-iou``: an IoU in [0, 1], or ``peaks`` (None: CenterNet's 3 x 3
    maxima of the RGB heatmap)."""
    if text == "peaks":
        return None
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"an IoU in [0, 1] or 'peaks', got {text!r}") from None
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"an IoU in [0, 1] or 'peaks', got {text!r}")
    return value


def positive_int_list(text: str) -> tuple[int, ...]:
    """Comma-separated integers >= 1, e.g. ``1,5,10``."""
    try:
        values = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"must be comma-separated integers, got {text!r}"
        ) from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"must be integers >= 1, got {text!r}")
    return values


def float_list(text: str) -> tuple[float, ...]:
    """Comma-separated numbers, e.g. ``0.7,0.15,0.15``."""
    try:
        return tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be comma-separated numbers, got {text!r}") from None


def key_value(text: str) -> tuple[str, Any]:
    """``KEY=VALUE`` with VALUE parsed as JSON where it is JSON (numbers, lists,
    dicts, ``true``), else kept as a string."""
    key, sep, raw = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    return key, value


def folder(text: str) -> Path:
    """A path that is a folder or does not exist yet (never an existing file)."""
    path = Path(text)
    if path.exists() and not path.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is a file, not a folder")
    return path


def check_writable(path: str | os.PathLike[str], flag: str) -> Path:
    """``path`` as a Path once its nearest existing folder (itself or above) can be written.

    Raises :class:`~detector.errors.DataError` naming ``flag`` and the folder
    otherwise, or when a file stands where a folder must be; commands call it
    before any work, so an unwritable output fails in one line, not at the end.
    Creates nothing.
    """
    out = Path(path)
    # An existing file is replaced through its folder; else the nearest existing folder.
    folder = out.absolute().parent if out.is_file() else out.absolute()
    while not folder.exists():
        folder = folder.parent
    if not folder.is_dir():
        raise DataError(f"argument {flag}: {str(out)!r} lies below the file {str(folder)!r}")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise DataError(
            f"argument {flag}: {str(out)!r}: the folder {str(folder)!r} is not writable"
        )
    try:
        # os.access says yes to root on a read-only file system: try for real.
        fd, probe = tempfile.mkstemp(prefix=".mcff-write-test-", dir=folder)
    except OSError as exc:
        raise DataError(
            f"argument {flag}: {str(out)!r}: cannot write in {str(folder)!r}: {exc}"
        ) from None
    os.close(fd)
    os.unlink(probe)
    return out


def usage_error(command: str, message: str | BaseException, status: int = 2) -> int:
    """Print ``mcff COMMAND: error: MESSAGE`` to stderr and return ``status``."""
    print(f"mcff {command}: error: {message}", file=sys.stderr)
    return status
