"""The speed-matched comparison of docs/agents.md: crashes against mean speed over training runs.

    # add runs to the table from the JSON that studies/agent_study.sh and `mcff agent eval` write:
    python studies/agent_tradeoff.py add --runs docs/results/ppo_mix_runs.csv \\
        --eval agent_eval --limit 0.3 --seeds 2,3,4 \\
        --pattern 'ppo_{perception}_mix_g99_lag03_s{seed}_25000' [--pattern ...]
    # the fit, the speed bands and the plot:
    python studies/agent_tradeoff.py report --runs docs/results/ppo_mix_runs.csv --out tradeoff
    # runs without a training seed (a rule's settings): one row per report, numbered
    python studies/agent_tradeoff.py add-reports --runs rules.csv --perception blind \\
        --limit none rule_eval/blind_T2.0.json rule_eval/blind_T2.5.json

``add`` pools the ``--pattern`` reports of each run (disjoint episode sets, as
studies/agent_seeds.py does) into one row per perception, limit and seed, and
refuses a row the table already has, or a missing report, before it writes
anything. ``add-reports`` adds one row per given report under one
perception, for policies that have no training seed (the cautious rule at
several settings): its ``seed`` column numbers them after that perception's
rows already in the table, and ``source`` names each report. ``report``
writes ``tradeoff.md`` (the logistic fit of ``tradeoff`` with its three
tests, fitted crash rates at a few speeds, the runs per speed band) and
``tradeoff.png`` (each run a point with its Wilson interval, the two
fitted curves).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np
from agent_seeds import merge, metric, only_preset  # studies/, beside this script
from detector_tables import load, table
from tradeoff import (
    TradeoffResult,
    TradeoffRun,
    fit_tradeoff,
    read_runs,
    speed_bands,
    write_runs,
)

from agents.evaluate import wilson_interval

MARKERS = {"none": "o", "0.1": "s", "0.3": "^"}


def collect(
    eval_dir: Path, patterns: list[str], perceptions: list[str], seeds: list[int], limit: str
) -> list[TradeoffRun]:
    """One row per perception and seed pooling its reports; FileNotFoundError if one is missing."""
    runs = []
    for perception in perceptions:
        for seed in seeds:
            paths = [
                eval_dir / (p.format(perception=perception, seed=seed) + ".json") for p in patterns
            ]
            loaded = [load(path) for path in paths]
            missing = [str(path) for path, r in zip(paths, loaded, strict=True) if r is None]
            if missing:
                raise FileNotFoundError(f"missing evaluation report(s): {', '.join(missing)}")
            report = merge(loaded)
            assert report is not None  # every report loaded
            source = " + ".join(path.name for path in paths)
            runs.append(run_row(report, perception, limit, seed, source))
    return runs


def run_row(
    report: dict[str, Any], perception: str, limit: str, seed: int, source: str
) -> TradeoffRun:
    """The table row of one (pooled) evaluation report's only preset."""
    episodes = only_preset(report)["episodes"]
    return TradeoffRun(
        perception=perception,
        limit=limit,
        seed=seed,
        episodes=len(episodes),
        crashes=sum(bool(e["crashed"]) for e in episodes),
        mean_speed_mps=round(metric(report, "mean_speed_mps"), 2),
        mean_return=round(metric(report, "return"), 2),
        source=source,
    )


def run_from_report(path: Path, perception: str, limit: str, seed: int) -> TradeoffRun:
    """One row from one evaluation report; FileNotFoundError if it is missing."""
    report = load(path)
    if report is None:
        raise FileNotFoundError(f"missing evaluation report: {path}")
    return run_row(report, perception, limit, seed, path.name)


def fit_lines(result: TradeoffResult, speeds: list[float]) -> list[str]:
    b0, b1, b2 = result.coef
    low, high = result.odds_ratio_ci
    (pl, ph), (ql, qh) = result.odds_ratio_profile_ci, result.odds_ratio_quasi_ci
    flip = "exact" if result.sign_flip_exact else "random"
    rows = [
        [
            f"{v:.0f}",
            f"{result.crash_rate(result.a, v):.4f}",
            f"{result.crash_rate(result.b, v):.4f}",
        ]
        for v in speeds
    ]
    return [
        f"logit P(crash) = {b0:.2f} {b1:+.3f} (v - {result.reference_speed_mps:.2f} m/s)"
        f" {b2:+.2f} [{result.a}]  (standard errors {result.se[0]:.2f}, {result.se[1]:.3f},"
        f" {result.se[2]:.2f})",
        "",
        f"- odds ratio {result.a} / {result.b} at equal mean speed: **{result.odds_ratio:.2f}**"
        f" (Wald 95 % [{low:.2f}, {high:.2f}]; profile likelihood [{pl:.2f}, {ph:.2f}],"
        f" quasi-binomial [{ql:.2f}, {qh:.2f}])"
        + (f"; separated: no run of {result.separated} crashed" if result.separated else ""),
        f"- likelihood-ratio test of no offset: chi2 = {result.lr_statistic:.2f},"
        f" p = {result.lr_p:.3g}",
        f"- the same, quasi-binomial (dispersion {result.dispersion:.2f}):"
        f" p = {result.quasi_p:.3g}",
        f"- sign-flip test over {result.pairs} pairs ({flip}): p = {result.sign_flip_p:.3g}",
        "",
        table(["mean speed (m/s)", f"fitted P(crash), {result.a}", f"{result.b}"], rows),
    ]


def band_lines(runs: list[TradeoffRun], edges: list[float], a: str, b: str) -> list[str]:
    bounds = ["0", *(f"{e:g}" for e in edges), "inf"]
    rows = []
    for i, band in enumerate(speed_bands(runs, edges, [a, b])):
        row = [f"[{bounds[i]}, {bounds[i + 1]})"]
        for side in (a, b):
            count, crashes, episodes = band[side]
            rate = f"{crashes / episodes:.3f}" if episodes else "-"
            row.append(f"{count} runs, {crashes} / {episodes} = {rate}")
        rows.append(row)
    return [table(["run mean speed (m/s)", f"{a}: crashed / episodes", f"{b}"], rows)]


def plot(runs: list[TradeoffRun], result: TradeoffResult, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    speeds = np.linspace(
        min(r.mean_speed_mps for r in runs) - 0.5, max(r.mean_speed_mps for r in runs) + 0.5, 200
    )
    for side, colour in ((result.a, "tab:blue"), (result.b, "tab:orange")):
        mine = [r for r in runs if r.perception == side]
        for limit in sorted({r.limit for r in mine}):
            points = [r for r in mine if r.limit == limit]
            rates = np.array([r.crashes / r.episodes for r in points])
            bounds = np.array([wilson_interval(r.crashes, r.episodes) for r in points])
            ax.errorbar(
                [r.mean_speed_mps for r in points],
                rates,
                yerr=[rates - bounds[:, 0], bounds[:, 1] - rates],
                fmt=MARKERS.get(limit, "D"),
                color=colour,
                capsize=2,
                alpha=0.8,
                label=f"{side}, " + ("unconstrained" if limit == "none" else f"cost limit {limit}"),
            )
        ax.plot(speeds, [result.crash_rate(side, v) for v in speeds], color=colour, lw=1.5)
    ax.set_xlabel("mean speed of the run (m/s)")
    ax.set_ylabel("collision rate (per episode)")
    ax.set_title(f"{result.a} / {result.b}: odds ratio at equal speed {result.odds_ratio:.2f}")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    commands = parser.add_subparsers(dest="command", required=True)
    add = commands.add_parser("add", help="append runs from evaluation JSON to the table")
    add.add_argument("--runs", type=Path, required=True)
    add.add_argument("--eval", type=Path, required=True)
    add.add_argument("--pattern", action="append", required=True)
    add.add_argument(
        "--limit", required=True, help="the cost limit the runs trained under, or 'none'"
    )
    add.add_argument("--seeds", required=True)
    add.add_argument("--perceptions", default="mcff,blind")
    reports = commands.add_parser(
        "add-reports", help="append one row per report, for runs without a training seed"
    )
    reports.add_argument("--runs", type=Path, required=True)
    reports.add_argument("--perception", required=True)
    reports.add_argument("--limit", default="none")
    reports.add_argument("reports", type=Path, nargs="+")
    report = commands.add_parser("report", help="the fit, speed bands and plot")
    report.add_argument("--runs", type=Path, required=True)
    report.add_argument("--out", type=Path, required=True)
    report.add_argument("--a", default="mcff")
    report.add_argument("--b", default="blind")
    report.add_argument("--bands", default="14,16,18,19", help="speed band edges, m/s")
    args = parser.parse_args()

    if args.command == "add":
        old = read_runs(args.runs) if args.runs.exists() else []
        new = collect(
            args.eval,
            args.pattern,
            args.perceptions.split(","),
            [int(s) for s in args.seeds.split(",")],
            args.limit,
        )
        write_runs(old + new, args.runs)  # refuses a duplicate before it writes
        for run in new:
            print(
                f"{run.perception} limit {run.limit} seed {run.seed}:"
                f" {run.crashes} / {run.episodes}, {run.mean_speed_mps} m/s"
            )
        return

    if args.command == "add-reports":
        old = read_runs(args.runs) if args.runs.exists() else []
        first = 1 + max((r.seed for r in old if r.perception == args.perception), default=-1)
        new = [
            run_from_report(path, args.perception, args.limit, first + i)
            for i, path in enumerate(args.reports)
        ]
        write_runs(old + new, args.runs)
        for run in new:
            print(
                f"{run.perception} run {run.seed} ({run.source}): {run.crashes} / {run.episodes},"
                f" {run.mean_speed_mps} m/s"
            )
        return

    runs = read_runs(args.runs)
    edges = [float(e) for e in args.bands.split(",")]
    args.out.mkdir(parents=True, exist_ok=True)
    result = fit_tradeoff(runs, args.a, args.b, rng=np.random.default_rng(0))
    speeds = [14.0, 16.0, 18.0, 20.0]
    lines = [f"# Crashes against speed: {len(runs)} runs from {args.runs}", ""]
    lines += ["## All runs", "", *fit_lines(result, speeds), ""]
    constrained_runs = [r for r in runs if r.limit != "none"]
    if {r.perception for r in constrained_runs} >= {args.a, args.b}:
        constrained = fit_tradeoff(constrained_runs, args.a, args.b, rng=np.random.default_rng(0))
        lines += ["## Constrained runs only", "", *fit_lines(constrained, speeds), ""]
    lines += ["## Runs by their mean speed", "", *band_lines(runs, edges, args.a, args.b), ""]
    (args.out / "tradeoff.md").write_text("\n".join(lines))
    plot(runs, result, args.out / "tradeoff.png")
    print("\n".join(lines))
    print(f"wrote {args.out / 'tradeoff.md'} and {args.out / 'tradeoff.png'}")


if __name__ == "__main__":
    main()
