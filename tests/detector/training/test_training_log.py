"""Training log: CSV round trip, Pearson r, the Fig. 2 plot, TensorBoard files."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

from detector.training.training_log import (
    LOG_COLUMNS,
    TensorBoardLog,
    log_paths,
    pearson_r,
    plot_training_log,
    read_history,
    read_log,
    write_log,
)


def make_rows(u: list[float], nmi: list[float]) -> list[dict[str, float]]:
    rows = []
    for k, (width, info) in enumerate(zip(u, nmi, strict=True)):
        row = {c: 0.1 * k + j for j, c in enumerate(LOG_COLUMNS)}
        row.update(epoch=k + 1, u_mean=width, nmi_mean=info)
        rows.append(row)
    return rows


def test_log_paths_sit_beside_the_checkpoint() -> None:
    csv_path, tb = log_paths("/runs/mcff.pt")
    assert csv_path == Path("/runs/mcff_log.csv")
    assert tb == Path("/runs/mcff_tb")


def test_csv_round_trip_is_exact(tmp_path: Path) -> None:
    rows = make_rows([1.0 / 3, 2.5, 1e-9], [0.1, 0.2, 0.3])
    path = write_log(tmp_path / "run_log.csv", rows)
    header = path.read_text().splitlines()[0].split(",")
    assert tuple(header) == LOG_COLUMNS
    back = read_log(path)
    assert len(back) == 3
    for a, b in zip(rows, back, strict=True):
        assert b == {c: a[c] for c in LOG_COLUMNS}
        assert isinstance(b["epoch"], int)


def test_write_log_rejects_an_incomplete_row(tmp_path: Path) -> None:
    row = make_rows([1.0], [0.5])[0]
    del row["score_bce"]
    with pytest.raises(ValueError, match="score_bce"):
        write_log(tmp_path / "x.csv", [row])


def test_read_log_names_a_missing_column(tmp_path: Path) -> None:
    path = tmp_path / "bad.csv"
    path.write_text("epoch,u_mean\n1,0.5\n")
    with pytest.raises(ValueError, match="nmi_mean"):
        read_log(path)
    with pytest.raises(FileNotFoundError, match="nope.csv"):
        read_log(tmp_path / "nope.csv")


def test_pearson_r_known_values() -> None:
    assert pearson_r(np.array([1.0, 2, 3, 4]), np.array([8.0, 6, 4, 2])) == pytest.approx(-1.0)
    # x = 1..3, y = (1, 3, 2): cov = 1, var_x = 2, var_y = 2 -> r = 0.5.
    assert pearson_r(np.array([1.0, 2, 3]), np.array([1.0, 3, 2])) == pytest.approx(0.5)
    assert math.isnan(pearson_r(np.array([1.0]), np.array([2.0])))
    assert math.isnan(pearson_r(np.array([1.0, 1.0]), np.array([2.0, 3.0])))


@settings(max_examples=30, deadline=None)
@given(st.lists(st.tuples(st.floats(-5, 5), st.floats(-5, 5)), min_size=3, max_size=20))
def test_pearson_r_matches_numpy(pairs: list[tuple[float, float]]) -> None:
    a, b = (np.array(v) for v in zip(*pairs, strict=True))
    if np.ptp(a) < 1e-3 or np.ptp(b) < 1e-3:
        return
    assert pearson_r(a, b) == pytest.approx(np.corrcoef(a, b)[0, 1], abs=1e-9)


def test_plot_writes_a_png_and_reports_r(tmp_path: Path) -> None:
    u = [2.0, 1.6, 1.3, 1.1, 1.0]
    nmi = [0.2, 0.3, 0.35, 0.5, 0.45]
    path = write_log(tmp_path / "run_log.csv", make_rows(u, nmi))
    summary = plot_training_log(path, tmp_path / "fig" / "fig2.png")
    assert summary.epochs == 5
    assert summary.pearson_r == pytest.approx(np.corrcoef(u, nmi)[0, 1])
    assert summary.pearson_r < -0.8
    with Image.open(tmp_path / "fig" / "fig2.png") as image:
        assert image.format == "PNG"
        assert image.size == (720, 432)
        # Not a blank canvas: both curves' colours are drawn.
        pixels = np.asarray(image.convert("RGB")).reshape(-1, 3).astype(int)
    blue = np.abs(pixels - [31, 119, 180]).sum(axis=1) < 30
    red = np.abs(pixels - [214, 39, 40]).sum(axis=1) < 30
    assert blue.sum() > 50 and red.sum() > 50


def test_a_checkpoints_history_plots_like_its_csv(
    tmp_path: Path, write_untrained_checkpoint
) -> None:
    import torch

    from detector.io.checkpoint import load_checkpoint, save_checkpoint

    rows = make_rows([2.0, 1.5, 1.2], [0.3, 0.4, 0.45])
    bare = load_checkpoint(write_untrained_checkpoint(tmp_path / "bare.pt"))
    with pytest.raises(ValueError, match="no training history"):
        read_history(tmp_path / "bare.pt")
    ckpt = save_checkpoint(
        tmp_path / "run.pt",
        configs=bare["configs"],
        models={
            k: {n: torch.as_tensor(v) for n, v in m.items()} for k, m in bare["models"].items()
        },
        training={"history": rows},
    )
    csv = write_log(tmp_path / "run_log.csv", rows)
    assert read_history(ckpt) == read_log(csv)
    from_ckpt = plot_training_log(ckpt, tmp_path / "a.png")
    from_csv = plot_training_log(csv, tmp_path / "b.png")
    assert from_ckpt == from_csv and from_ckpt.epochs == 3


def test_the_shipped_checkpoint_carries_its_fig2_history() -> None:
    rows = read_history("default")
    assert len(rows) >= 2
    assert all(np.isfinite([r["u_mean"], r["nmi_mean"]]).all() for r in rows)


def test_plot_of_an_empty_log_raises(tmp_path: Path) -> None:
    path = write_log(tmp_path / "empty_log.csv", [])
    with pytest.raises(ValueError, match="no epochs"):
        plot_training_log(path, tmp_path / "x.png")


def test_tensorboard_writes_event_files(tmp_path: Path) -> None:
    board = TensorBoardLog(tmp_path / "tb")
    if not board.active:
        pytest.skip("tensorboard is not installed")
    for row in make_rows([1.0, 0.5], [0.1, 0.2]):
        board.log_epoch(row)
    board.close()
    events = list((tmp_path / "tb").glob("events.out.tfevents.*"))
    assert events and events[0].stat().st_size > 0
    disabled = TensorBoardLog(tmp_path / "off", enabled=False)
    disabled.log_epoch(make_rows([1.0], [0.1])[0])
    assert not disabled.active and not (tmp_path / "off").exists()
