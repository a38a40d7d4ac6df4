"""The detector's training log: per-epoch CSV, TensorBoard scalars, progress bar, Fig. 2.

Beside a checkpoint ``DIR/NAME.pt`` a run writes ``DIR/NAME_log.csv`` (one row
per epoch, columns :data:`LOG_COLUMNS`) and TensorBoard event files under
``DIR/NAME_tb/`` (the same scalars, tagged ``train/<column>``). The CSV is
rewritten whole and atomically after each epoch from the history stored in
the checkpoint, so the two never disagree, even after an interrupted run is
resumed.

:func:`plot_training_log` draws the paper's Fig. 2 from a CSV (or the history
stored in a checkpoint, e.g. the shipped one's): the epoch mean
of the interval width ``U`` (metres, left axis) and of the clipped NMI (right
axis), and reports the Pearson correlation of the two per-epoch series (the
paper finds them inversely correlated).
"""

from __future__ import annotations

import csv
import io
import math
import os
import tempfile
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from tqdm.auto import tqdm

from detector.io.kitti import file_mode

LOG_COLUMNS: tuple[str, ...] = (
    "epoch",
    "objective",
    "total",
    "smooth_l1",
    "kl",
    "intscore",
    "comcal",
    "cal",
    "sharp",
    "u_mean",
    "nmi_mean",
    "nmi_raw_mean",
    "coverage_lo",
    "coverage_hi",
    "interval_coverage",
    "score_bce",
    "fallback_fraction",
    "learning_rate",
    "samples_per_s",
    "seconds",
)
"""CSV columns, per epoch: ``epoch`` (1-based); ``objective`` the optimised loss
(``total + score_weight * score_bce``); the :class:`detector.training.loss.LossOutput`
terms' batch means (``total`` ... ``sharp``, ``u_mean`` = mean interval width U
in metres, ``nmi_mean`` the clipped NMI, ``coverage_lo`` / ``coverage_hi`` the
fractions of ``y <= Q_l`` / ``y <= Q_h``, ``interval_coverage`` of ``Q_l <= y
<= Q_h``); ``nmi_raw_mean`` the unclipped NMI; ``score_bce`` the score head's
BCE over positives and negatives; ``fallback_fraction`` of samples whose fusion
needed the eigenvalue fallback; ``learning_rate`` at the epoch's last step;
``samples_per_s`` training throughput; ``seconds`` the epoch's wall time."""


def log_paths(checkpoint: str | os.PathLike[str]) -> tuple[Path, Path]:
    """``(csv, tensorboard folder)`` beside a checkpoint: ``<stem>_log.csv``, ``<stem>_tb/``."""
    path = Path(checkpoint)
    return path.with_name(f"{path.stem}_log.csv"), path.with_name(f"{path.stem}_tb")


def write_log(path: str | os.PathLike[str], rows: Sequence[Mapping[str, float]]) -> Path:
    """Write every epoch row atomically (temporary file, then rename) with :data:`LOG_COLUMNS`."""
    path = Path(path)
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=LOG_COLUMNS, extrasaction="ignore")
    writer.writeheader()
    for row in rows:
        missing = [c for c in LOG_COLUMNS if c not in row]
        if missing:
            raise ValueError(f"log row for epoch {row.get('epoch')} lacks columns {missing}")
        writer.writerow(
            {c: int(row[c]) if c == "epoch" else repr(float(row[c])) for c in LOG_COLUMNS}
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", newline="") as handle:
            handle.write(buffer.getvalue())
        # mkstemp makes the file private; a log is as readable as any other output.
        os.chmod(tmp, file_mode())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


PLOT_COLUMNS: tuple[str, ...] = ("epoch", "u_mean", "nmi_mean")
"""Columns Fig. 2 needs, in a CSV or a checkpoint's history."""


def is_checkpoint_source(source: str | os.PathLike[str]) -> bool:
    """Whether a run's log ``source`` names a checkpoint (``"default"`` or a ``.pt``) or a CSV."""
    return str(source) == "default" or Path(source).suffix == ".pt"


def read_log(path: str | os.PathLike[str]) -> list[dict[str, float]]:
    """A training CSV -> one dict per epoch (``epoch`` an int, the rest floats).

    Raises ValueError naming the file when it is missing a column the plot needs.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no training log {path}")
    with path.open(newline="") as handle:
        reader = csv.DictReader(handle)
        columns = reader.fieldnames or []
        for needed in PLOT_COLUMNS:
            if needed not in columns:
                raise ValueError(f"training log {path} has no column {needed!r}")
        rows: list[dict[str, float]] = []
        for line in reader:
            row: dict[str, float] = {
                k: float(v) for k, v in line.items() if k is not None and v not in (None, "")
            }
            row["epoch"] = int(row["epoch"])
            rows.append(row)
    return rows


def read_history(source: str | os.PathLike[str]) -> list[dict[str, float]]:
    """Per-epoch rows of a run: its CSV log, or the history inside its checkpoint.

    A ``.pt`` path or ``"default"`` (the shipped checkpoint, whose CSV is not
    shipped) reads ``training.history`` from the checkpoint; anything else is
    read as a CSV by :func:`read_log`.
    """
    if not is_checkpoint_source(source):
        return read_log(source)
    from detector.io.checkpoint import load_checkpoint

    history = load_checkpoint(source).get("training", {}).get("history")
    if not history:
        raise ValueError(f"checkpoint {source} stores no training history")
    rows = [dict(row) for row in history]
    for needed in PLOT_COLUMNS:
        if any(needed not in row for row in rows):
            raise ValueError(f"training history of {source} has no column {needed!r}")
    return rows


class TensorBoardLog:
    """Epoch scalars into ``folder`` with ``torch.utils.tensorboard`` (imported lazily).

    When the ``tensorboard`` package is missing, a warning says so once and the
    CSV stays the only log.
    """

    def __init__(self, folder: str | os.PathLike[str], enabled: bool = True) -> None:
        self.folder = Path(folder)
        self._writer: Any = None
        if not enabled:
            return
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            warnings.warn(
                "tensorboard is not installed (pip install tensorboard): "
                "training logs go to the CSV only",
                stacklevel=2,
            )
            return
        self._writer = SummaryWriter(log_dir=str(self.folder))

    @property
    def active(self) -> bool:
        return self._writer is not None

    def log_epoch(self, row: Mapping[str, float]) -> None:
        if self._writer is None:
            return
        step = int(row["epoch"])
        for name, value in row.items():
            if name != "epoch":
                self._writer.add_scalar(f"train/{name}", float(value), step)
        self._writer.flush()

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None


def progress_bar(total: int, initial: int, enabled: bool, desc: str = "MCFF train") -> tqdm:
    """A tqdm bar over training steps (the caller sets the ``loss`` postfix)."""
    return tqdm(total=total, initial=initial, desc=desc, unit="batch", disable=not enabled)


class FigureSummary(NamedTuple):
    """``pearson_r`` of per-epoch mean U and mean NMI (NaN with fewer than two
    epochs or a constant series); ``epochs`` plotted."""

    pearson_r: float
    epochs: int


def pearson_r(a: np.ndarray, b: np.ndarray) -> float:
    """Pearson correlation of two (n,) series; NaN when n < 2 or either is constant."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"series must be two (n,) arrays, got {a.shape} and {b.shape}")
    if len(a) < 2:
        return math.nan
    da, db = a - a.mean(), b - b.mean()
    denom = math.sqrt(float(da @ da) * float(db @ db))
    return float(da @ db) / denom if denom > 0 else math.nan


def plot_training_log(
    source: str | os.PathLike[str], out_png: str | os.PathLike[str]
) -> FigureSummary:
    """Draw the paper's Fig. 2 (mean U and mean NMI per epoch, two y-axes) into a PNG.

    ``source`` is a training CSV or a checkpoint (:func:`read_history`). Uses
    matplotlib's Agg canvas directly (no global backend switch, no display).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    rows = read_history(source)
    if not rows:
        raise ValueError(f"training log {source} has no epochs")
    epochs = np.array([r["epoch"] for r in rows], dtype=np.int64)
    u = np.array([r["u_mean"] for r in rows])
    nmi = np.array([r["nmi_mean"] for r in rows])
    r = pearson_r(u, nmi)

    figure = Figure(figsize=(6.0, 3.6), dpi=120)
    FigureCanvasAgg(figure)
    ax_u = figure.add_subplot(1, 1, 1)
    ax_nmi = ax_u.twinx()
    line_u = ax_u.plot(epochs, u, color="tab:blue", marker="o", ms=3, label="mean uncertainty U")
    line_n = ax_nmi.plot(epochs, nmi, color="tab:red", marker="s", ms=3, label="mean NMI")
    ax_u.set_xlabel("epoch")
    ax_u.set_ylabel("mean interval width U (m)", color="tab:blue")
    ax_nmi.set_ylabel("mean NMI (clipped)", color="tab:red")
    ax_u.set_title(f"Uncertainty and NMI over training (Pearson r = {r:.3f})")
    ax_u.grid(alpha=0.3)
    # Below the axes: inside them it would hide a curve on one of the two scales.
    figure.tight_layout(rect=(0.0, 0.07, 1.0, 1.0))
    figure.legend(handles=line_u + line_n, loc="lower center", ncol=2, frameon=False)
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(out, format="png")
    return FigureSummary(pearson_r=r, epochs=len(rows))
