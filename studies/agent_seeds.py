"""The training-seed table of docs/agents.md from the JSON that studies/agent_study.sh writes.

    python studies/agent_seeds.py --eval agent_eval --seeds 0,1,2 \\
        --pattern 'ppo_{perception}_mix_g99_s{seed}_25000' [--pattern ...] [--a mcff] [--b blind] \\
        [--by-weather]

Reads ``EVAL/<pattern>.json`` (``mcff agent eval``) for perceptions A and B
and every seed (``--a LABEL=TEXT`` puts TEXT in place of ``{perception}`` and
names the side LABEL, so that the same runs can be compared across another
part of the file name, e.g. ``--a sampled=_stoch --b deterministic=`` on
``..._s{seed}_25000{perception}``); a missing file is a row of dashes, never a number from
elsewhere. Several ``--pattern`` pool evaluations of the same runs on
disjoint episode sets (e.g. two evaluation seeds) into one report per run.
Per seed: each side's collision rate, mean speed and return, and the paired
crashes on the shared episode seeds (McNemar). Over seeds: the
mean with a Student-t interval over training seeds, A's collision rate
relative to B's (the target's "30 % lower"), its speed relative to B's, the
paired t-test and the exact sign-flip test over seeds of the collision-rate
difference (the latter assumes no normality; up to 20 seeds), and McNemar on
all episodes pooled. ``--by-weather`` adds the seeds' episodes pooled by the
weather each one drew (weather-mix reports): crashes, mean speed and the
paired crashes per weather, which shows whether an agent slows down where its
perception degrades.
"""

from __future__ import annotations

import argparse
import math
import statistics
from pathlib import Path
from typing import Any

from detector_tables import load, table  # studies/, beside this script

from agents.compare import MAX_SIGN_FLIP_PAIRS, mcnemar_exact_p, paired_crashes, sign_flip_p
from agents.evaluate import EpisodeStats, mean_interval, summarize, t_two_sided_p

METRICS = ("collision_rate", "mean_speed_mps", "return")


def only_preset(report: dict[str, Any]) -> dict[str, Any]:
    presets = report["presets"]
    if len(presets) != 1:
        raise ValueError(f"expected one weather preset per report, got {sorted(presets)}")
    return dict(next(iter(presets.values())))


def metric(report: dict[str, Any], name: str) -> float:
    """The report's estimate of one metric (its only preset)."""
    return float(only_preset(report)["metrics"][name]["value"])


def discordant(a: dict[str, Any], b: dict[str, Any]) -> tuple[int, int]:
    """(only A crashed, only B crashed) over shared episodes; ValueError if seeds differ."""
    counts = paired_crashes(only_preset(a)["episodes"], only_preset(b)["episodes"])
    if counts is None:
        raise ValueError("the two reports were not evaluated on the same episode seeds")
    return counts[1], counts[2]


def merge(reports: list[dict[str, Any] | None]) -> dict[str, Any] | None:
    """Reports of one run on disjoint episode sets -> one report over all their episodes.

    None if any is missing; ValueError if two share an episode seed (then they
    are not separate evaluations and pooling would count episodes twice).
    """
    if any(report is None for report in reports):
        return None
    present = [report for report in reports if report is not None]
    if len(present) == 1:
        return present[0]
    episodes = [e for report in present for e in only_preset(report)["episodes"]]
    seeds = [e["seed"] for e in episodes]
    if len(set(seeds)) != len(seeds):
        raise ValueError("the reports share episode seeds: pooling would count episodes twice")
    stats = [EpisodeStats(**e) for e in episodes]
    metrics = {name: {"value": est.value} for name, est in summarize(stats).items()}
    return {"presets": {"pooled": {"episodes": episodes, "metrics": metrics}}}


def fmt(value: float, spec: str) -> str:
    return format(value, spec) if math.isfinite(value) else "-"


def weather_table(pairs: list[tuple[dict[str, Any], dict[str, Any]]], a: str, b: str) -> str:
    """Episodes of paired (A, B) reports pooled by the weather each drew, as markdown.

    Per weather: each side's ``crashed / episodes`` and mean speed over those
    episodes (m/s), and the paired crashes (only A / only B, exact McNemar).
    ValueError if an episode lacks its weather, or two paired reports' episodes
    differ in seed or weather.
    """
    by_weather: dict[str, tuple[list[dict[str, Any]], list[dict[str, Any]]]] = {}
    for ra, rb in pairs:
        eps_a, eps_b = only_preset(ra)["episodes"], only_preset(rb)["episodes"]
        if [e["seed"] for e in eps_a] != [e["seed"] for e in eps_b]:
            raise ValueError("the two reports were not evaluated on the same episode seeds")
        for ea, eb in zip(eps_a, eps_b, strict=True):
            if ea.get("weather") is None or ea.get("weather") != eb.get("weather"):
                raise ValueError(
                    f"episode seed {ea['seed']}: weather {ea.get('weather')!r} against "
                    f"{eb.get('weather')!r}; --by-weather needs the weather each episode drew"
                )
            side_a, side_b = by_weather.setdefault(ea["weather"], ([], []))
            side_a.append(ea)
            side_b.append(eb)
    header = ["weather", f"{a} crashed", f"{a} speed (m/s)", f"{b} crashed", f"{b} speed (m/s)"]
    header += [f"only {a} / only {b} crashed", "McNemar p"]
    rows = []
    for weather in sorted(by_weather):
        row = [weather]
        for episodes in by_weather[weather]:
            crashed = sum(bool(e["crashed"]) for e in episodes)
            speed = statistics.mean(e["mean_speed_mps"] for e in episodes)
            row += [f"{crashed} / {len(episodes)}", f"{speed:.1f}"]
        counts = paired_crashes(*by_weather[weather])
        assert counts is not None  # same seeds, checked above
        _, only_a, only_b = counts
        rows.append(row + [f"{only_a} / {only_b}", f"{mcnemar_exact_p(only_a, only_b):.3g}"])
    return table(header, rows)


def seeds_report(
    eval_dir: Path,
    patterns: list[str],
    seeds: list[int],
    a: str,
    b: str,
    stems: dict[str, str] | None = None,
    by_weather: bool = False,
) -> str:
    """The per-seed table and the over-seeds table, as markdown.

    ``stems`` maps a side's label to the text put in place of ``{perception}``
    (default: the label itself); ``by_weather`` appends ``weather_table`` over
    the seeds that have both reports.
    """
    stems = stems or {}
    reports = {
        (side, seed): merge(
            [
                load(
                    eval_dir
                    / (pattern.format(perception=stems.get(side, side), seed=seed) + ".json")
                )
                for pattern in patterns
            ]
        )
        for side in (a, b)
        for seed in seeds
    }
    header = ["training seed"]
    header += [f"{side} {m}" for side in (a, b) for m in ("collisions", "speed (m/s)", "return")]
    header += [f"only {a} / only {b} crashed", "McNemar p"]
    rows, paired = [], []
    both: list[tuple[dict[str, Any], dict[str, Any]]] = []
    values: dict[tuple[str, str], list[float]] = {}
    pooled = [0, 0]
    for seed in seeds:
        row = [str(seed)]
        for side in (a, b):
            report = reports[(side, seed)]
            for m, spec in zip(METRICS, (".2f", ".1f", ".2f"), strict=True):
                row.append(fmt(metric(report, m) if report else math.nan, spec))
        ra, rb = reports[(a, seed)], reports[(b, seed)]
        if ra and rb:
            both.append((ra, rb))
            only_a, only_b = discordant(ra, rb)
            pooled[0] += only_a
            pooled[1] += only_b
            row += [f"{only_a} / {only_b}", f"{mcnemar_exact_p(only_a, only_b):.3g}"]
            for side, report in ((a, ra), (b, rb)):
                for m in METRICS:
                    values.setdefault((side, m), []).append(metric(report, m))
            paired.append(metric(ra, "collision_rate") - metric(rb, "collision_rate"))
        else:
            row += ["-", "-"]
        rows.append(row)
    out = [table(header, rows), ""]
    if not paired:
        return "\n".join(out + ["No seed has both reports."]) + "\n"
    n = len(paired)
    summary = []
    for side in (a, b):
        cells = [side]
        for m, spec in zip(METRICS, (".3f", ".2f", ".2f"), strict=True):
            mean, low, high = mean_interval(values[(side, m)])
            if m == "collision_rate":  # a rate: the t interval is cut to its support
                low, high = max(low, 0.0), min(high, 1.0)
            cells.append(f"{fmt(mean, spec)} [{fmt(low, spec)}, {fmt(high, spec)}]")
        summary.append(cells)
    out += [
        table([f"over {n} seeds (mean, 95% t interval)", *METRICS], summary),
        "",
    ]
    coll_a = sum(values[(a, "collision_rate")]) / n
    coll_b = sum(values[(b, "collision_rate")]) / n
    speed_a = sum(values[(a, "mean_speed_mps")]) / n
    speed_b = sum(values[(b, "mean_speed_mps")]) / n
    relative = coll_a / coll_b - 1.0 if coll_b else math.nan
    out.append(
        f"- {a} collision rate relative to {b}: {fmt(relative, '+.1%')} (mean {coll_a:.3f} vs "
        f"{coll_b:.3f}); mean speed {fmt(speed_a / speed_b - 1.0, '+.1%')}."
    )
    if n >= 2:
        mean, sd = statistics.mean(paired), statistics.stdev(paired)
        if sd > 0:
            t = mean / (sd / math.sqrt(n))
        else:  # identical differences: t is infinite, or 0 when they are all 0
            t = math.copysign(math.inf, mean) if mean else 0.0
        p_value = t_two_sided_p(t, n - 1)
        flip = (
            f"; exact sign-flip p = {sign_flip_p(paired):.3g} (its floor {2 / 2**n:.3g})"
            if n <= MAX_SIGN_FLIP_PAIRS
            else ""
        )
        out.append(
            f"- paired over seeds, collision-rate difference {a} - {b}: mean {mean:+.3f}, "
            f"t = {fmt(t, '.2f')} ({n - 1} df), two-sided p = {fmt(p_value, '.3g')}{flip}."
        )
    out.append(
        f"- pooled over seeds and episodes: only {a} crashed {pooled[0]}, only {b} {pooled[1]}, "
        f"McNemar p = {mcnemar_exact_p(*pooled):.3g}."
    )
    if by_weather:
        out += ["", f"By the weather drawn, the {n} seeds' episodes pooled:", ""]
        out.append(weather_table(both, a, b))
    return "\n".join(out) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--eval", type=Path, required=True, help="folder of eval JSON")
    parser.add_argument(
        "--pattern",
        required=True,
        action="append",
        help="file stem with {perception} and {seed}; repeat to pool disjoint evaluations",
    )
    parser.add_argument("--seeds", required=True, help="training seeds, e.g. 0,1,2")
    parser.add_argument(
        "--a", default="mcff", help="side A: a perception, or LABEL=TEXT for {perception} (mcff)"
    )
    parser.add_argument("--b", default="blind", help="side B, as --a (default blind)")
    parser.add_argument(
        "--by-weather",
        action="store_true",
        help="also the episodes pooled by the weather each drew (weather-mix reports)",
    )
    args = parser.parse_args()
    sides = [spec.split("=", 1) if "=" in spec else [spec, spec] for spec in (args.a, args.b)]
    (a, a_stem), (b, b_stem) = sides
    if not a or not b or a == b:
        parser.error(f"--a and --b need two different non-empty labels, got {a!r} and {b!r}")
    try:
        seeds = [int(x) for x in args.seeds.split(",") if x]
    except ValueError:
        parser.error(f"--seeds must be comma-separated integers, got {args.seeds!r}")
    if not seeds:
        parser.error("--seeds names no seed")
    for pattern in args.pattern:
        if "{perception}" not in pattern or "{seed}" not in pattern:
            parser.error(f"--pattern must contain {{perception}} and {{seed}}, got {pattern!r}")
    if not args.eval.is_dir():
        parser.error(f"--eval {str(args.eval)!r} is not a folder")
    try:
        stems = {a: a_stem, b: b_stem}
        report = seeds_report(args.eval, args.pattern, seeds, a, b, stems, args.by_weather)
        print(report, end="")
    except ValueError as exc:
        parser.error(str(exc))


if __name__ == "__main__":
    main()
