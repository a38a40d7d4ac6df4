"""Several ``mcff agent eval`` reports in one table and one plot: ``mcff agent compare``.

Collision rate and mean speed are always shown together, since either alone is
gamed by a constant action (always SLOWER never crashes; always FASTER is fast).
The plot has one panel per weather preset: mean speed (x) against collision
rate (y), each policy a point with its 95% intervals as error bars.

Reports run with the same ``--seed`` and episode count share their episode
seeds (``agents.evaluate.episode_seeds``), so two policies met the same
traffic: for such pairs the table adds the paired crash counts and McNemar's
exact test, which is much sharper than comparing two independent intervals.
"""

from __future__ import annotations

import collections
import itertools
import json
import math
import statistics
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agents.evaluate import METRICS

TABLE_METRICS = (
    "collision_rate",
    "mean_speed_mps",
    "return",
    "cost_rate",
    "min_ttc_s",
    "progress_m",
)
"""Columns of the table after policy and preset."""
assert set(TABLE_METRICS) == set(METRICS)

_HEADERS = {
    "collision_rate": "collision rate",
    "mean_speed_mps": "mean speed (m/s)",
    "return": "return",
    "cost_rate": "cost rate",
    "min_ttc_s": "min TTC (s)",
    "progress_m": "progress (m)",
}


@dataclass(frozen=True)
class CompareResult:
    """The files ``compare`` wrote."""

    table_path: Path
    plot_path: Path


def load_report(path: Path) -> dict[str, Any]:
    """One evaluation JSON, checked for the layout ``agents.evaluate.evaluate`` writes."""
    if not path.is_file():
        raise FileNotFoundError(f"evaluation report {path} does not exist")
    report = json.loads(path.read_text())
    if not isinstance(report, dict) or "presets" not in report or "policy" not in report:
        raise ValueError(f"{path} is not an `mcff agent eval` report (no 'policy'/'presets')")
    return report


def _label(report: dict[str, Any]) -> str:
    return f"{report['policy']} ({report.get('perception', '?')})"


def unique_labels(labels: list[str], paths: list[Path]) -> list[str]:
    """``labels``, each repeated one suffixed with its report's file stem.

    Runs of one command with different training seeds share a label
    (``dqn (mcff)``); the file names tell them apart in the table and plot.
    """
    counts = collections.Counter(labels)
    return [
        f"{label} [{path.stem}]" if counts[label] > 1 else label
        for label, path in zip(labels, paths, strict=True)
    ]


def _cell(metric: dict[str, Any]) -> str:
    value, low, high = metric["value"], metric["low"], metric["high"]
    if low is None or high is None:
        return f"{value:.3g}"
    return f"{value:.3g} [{low:.3g}, {high:.3g}]"


def markdown_table(reports: list[tuple[str, dict[str, Any]]]) -> str:
    """A markdown table, one row per (policy, preset), cells ``value [low, high]``."""
    header = ["policy", "preset", "episodes", *(_HEADERS[m] for m in TABLE_METRICS)]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for label, report in reports:
        for preset, entry in report["presets"].items():
            metrics = entry["metrics"]
            cells = [label, preset, str(len(entry.get("episodes", [])) or report["episodes"])]
            cells += [_cell(metrics[m]) for m in TABLE_METRICS]
            lines.append("| " + " | ".join(cells) + " |")
    methods = "collision rate: Wilson score interval; other columns: Student t over episodes"
    return "\n".join(lines) + f"\n\nBrackets: 95% confidence intervals ({methods}).\n"


def mcnemar_exact_p(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p-value from the discordant counts of a paired binary outcome.

    Under the null each discordant pair is a fair coin: ``p = min(1, 2 P(X <= min))``
    with ``X ~ Binomial(only_a + only_b, 1/2)``; 1.0 when there is no discordant pair.
    """
    if only_a < 0 or only_b < 0:
        raise ValueError(f"discordant counts must be >= 0, got {only_a}, {only_b}")
    n = only_a + only_b
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, k) for k in range(min(only_a, only_b) + 1)) / 2.0**n
    return min(1.0, 2.0 * tail)


MAX_SIGN_FLIP_PAIRS = 20
"""``sign_flip_p`` enumerates 2^n sign patterns; beyond this many pairs it refuses."""


def sign_flip_p(differences: list[float]) -> float:
    """Two-sided exact sign-flip (Fisher-Pitman) p-value of paired differences' mean being 0.

    Under the null each difference is as likely with either sign: ``p`` is the
    fraction of the ``2^n`` sign patterns whose ``|sum|`` is at least the
    observed one (so never below ``2 / 2^n``, and 1.0 when every difference is
    0). Unlike the paired t-test it assumes no normality, which seed-level
    crash rates (mostly 0, a few large) do not have.
    """
    n = len(differences)
    if not 1 <= n <= MAX_SIGN_FLIP_PAIRS:
        raise ValueError(f"sign_flip_p needs 1 to {MAX_SIGN_FLIP_PAIRS} differences, got {n}")
    values = [float(d) for d in differences]
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"differences must be finite, got {differences}")
    observed = abs(math.fsum(values))
    patterns = (np.arange(2**n)[:, None] >> np.arange(n)) & 1  # (2^n, n), every sign pattern
    sums = np.abs((1 - 2 * patterns) @ np.array(values))
    # A tolerance, so that a pattern tying the observed sum is never lost to rounding.
    at_least = int(np.count_nonzero(sums >= observed - 1e-12 * (1.0 + observed)))
    return at_least / 2**n


def paired_crashes(
    eps_a: list[dict[str, Any]], eps_b: list[dict[str, Any]]
) -> tuple[int, int, int] | None:
    """``(both, only_a, only_b)`` crashed over two reports' episode lists, or None
    when they are empty or were not run on the same episode seeds."""
    if not eps_a or [e["seed"] for e in eps_a] != [e["seed"] for e in eps_b]:
        return None
    crash = [(bool(x["crashed"]), bool(y["crashed"])) for x, y in zip(eps_a, eps_b, strict=True)]
    return (
        sum(x and y for x, y in crash),
        sum(x and not y for x, y in crash),
        sum(y and not x for x, y in crash),
    )


def _paired_row(
    label_a: str,
    label_b: str,
    preset: str,
    eps_a: list[dict[str, Any]],
    eps_b: list[dict[str, Any]],
) -> dict[str, Any] | None:
    """One :func:`paired_collisions` row, or None when the episode seeds differ."""
    counts = paired_crashes(eps_a, eps_b)
    if counts is None:
        return None
    both, only_a, only_b = counts
    return {
        "a": label_a,
        "b": label_b,
        "preset": preset,
        "episodes": len(eps_a),
        "both": both,
        "only_a": only_a,
        "only_b": only_b,
        "p": mcnemar_exact_p(only_a, only_b),
    }


def paired_collisions(reports: list[tuple[str, dict[str, Any]]]) -> list[dict[str, Any]]:
    """Per preset, every pair of reports whose episodes have the same seeds, in order.

    Each row: ``a``, ``b`` (labels), ``preset``, ``episodes``, ``both``,
    ``only_a``, ``only_b`` (episodes where both / only one crashed) and ``p``
    (:func:`mcnemar_exact_p`). Pairs with different episode seeds are skipped.
    """
    rows = []
    for (label_a, report_a), (label_b, report_b) in itertools.combinations(reports, 2):
        for preset, entry_a in report_a["presets"].items():
            entry_b = report_b["presets"].get(preset, {})
            row = _paired_row(
                label_a, label_b, preset, entry_a.get("episodes", []), entry_b.get("episodes", [])
            )
            if row is not None:
                rows.append(row)
    return rows


def paired_table(rows: list[dict[str, Any]]) -> str:
    """Markdown of :func:`paired_collisions` rows ('' when there are none)."""
    if not rows:
        return ""
    lines = [
        "Paired collisions (same episode seeds; McNemar's exact test):",
        "",
        "| A | B | preset | episodes | both crashed | only A | only B | p |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['a']} | {r['b']} | {r['preset']} | {r['episodes']} | {r['both']} "
            f"| {r['only_a']} | {r['only_b']} | {r['p']:.3g} |"
        )
    return "\n".join(lines) + "\n"


def _weather_cell(episodes: list[dict[str, Any]]) -> str:
    """``crashed / episodes, mean speed`` of one weather's episodes."""
    crashed = sum(bool(e["crashed"]) for e in episodes)
    speed = statistics.fmean(e["mean_speed_mps"] for e in episodes)
    return f"{crashed} / {len(episodes)}, {speed:.1f}"


def weather_table(reports: list[tuple[str, dict[str, Any]]]) -> str:
    """Markdown of crashes / episodes and the mean speed (m/s, mean over episodes) per
    drawn weather, for presets whose episodes record it (the ``"mix"`` draws; reports
    written before it was recorded are skipped); '' when no report has it.

    The speed is what says whether a policy slows down where perception degrades.
    """
    rows: list[tuple[str, str, dict[str, list[dict[str, Any]]]]] = []
    for label, report in reports:
        for preset, entry in report["presets"].items():
            episodes = entry.get("episodes", [])
            if not episodes or any(e.get("weather") is None for e in episodes):
                continue
            by_weather: dict[str, list[dict[str, Any]]] = collections.defaultdict(list)
            for episode in episodes:
                by_weather[episode["weather"]].append(episode)
            if preset != "mix" and set(by_weather) == {preset}:
                continue  # one preset: the main table already says it
            rows.append((label, preset, by_weather))
    if not rows:
        return ""
    weathers = sorted({w for _, _, by_weather in rows for w in by_weather})
    lines = [
        "Collisions and mean speed by the weather drawn (crashed / episodes, m/s):",
        "",
        "| policy | preset | " + " | ".join(weathers) + " |",
        "|" + "---|" * (2 + len(weathers)),
    ]
    for label, preset, by_weather in rows:
        cells = [_weather_cell(by_weather[w]) if w in by_weather else "-" for w in weathers]
        lines.append(f"| {label} | {preset} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _errors(metric: dict[str, Any]) -> tuple[float, float]:
    value, low, high = metric["value"], metric["low"], metric["high"]
    if low is None or high is None:
        return 0.0, 0.0
    return value - low, high - value


_MARKERS = ("o", "s", "^", "D", "v", "P", "X")


def plot(reports: list[tuple[str, dict[str, Any]]], path: Path) -> None:
    """Collision rate vs mean speed per preset, with interval error bars, to ``path`` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    presets = sorted({p for _, r in reports for p in r["presets"]})
    fig, axes = plt.subplots(
        1, len(presets), figsize=(4.5 * len(presets) + 2.5, 4), squeeze=False, sharey=True
    )
    for ax, preset in zip(axes[0], presets, strict=True):
        for index, (label, report) in enumerate(reports):
            entry = report["presets"].get(preset)
            if entry is None:
                continue
            speed = entry["metrics"]["mean_speed_mps"]
            crash = entry["metrics"]["collision_rate"]
            ax.errorbar(
                speed["value"],
                crash["value"],
                xerr=[[e] for e in _errors(speed)],
                yerr=[[e] for e in _errors(crash)],
                # Ten colours, seven markers: up to 70 policies stay distinct.
                fmt=_MARKERS[index // 10 % len(_MARKERS)],
                capsize=3,
                color=f"C{index % 10}",
                label=label,
            )
        ax.set_title(preset)
        ax.set_xlabel("mean speed (m/s)")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("collision rate")
    axes[0][0].set_ylim(bottom=0.0)
    axes[0][-1].legend(fontsize="small", loc="upper left", bbox_to_anchor=(1.02, 1.0))
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def compare(inputs: list[Path], out_dir: Path) -> CompareResult:
    """Write ``out_dir/compare.md`` and ``out_dir/compare.png`` from the reports ``inputs``."""
    if not inputs:
        raise ValueError("inputs must name at least one evaluation report")
    loaded = [load_report(path) for path in inputs]
    labels = unique_labels([_label(report) for report in loaded], list(inputs))
    reports = list(zip(labels, loaded, strict=True))
    out_dir.mkdir(parents=True, exist_ok=True)
    table_path = out_dir / "compare.md"
    sources = "\n".join(f"- `{p}`" for p in inputs)
    extra = [paired_table(paired_collisions(reports)), weather_table(reports)]
    table_path.write_text(
        markdown_table(reports)
        + "".join(f"\n{part}" for part in extra if part)
        + "\nFrom:\n"
        + sources
        + "\n"
    )
    plot_path = out_dir / "compare.png"
    plot(reports, plot_path)
    return CompareResult(table_path, plot_path)
