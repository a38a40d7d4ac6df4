"""The logistic regression of crashes on speed and perception, against closed forms."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from tradeoff import (
    TradeoffRun,
    chi2_1_sf,
    fit_logistic,
    fit_tradeoff,
    profile_interval,
    read_runs,
    speed_bands,
    write_runs,
)


def run(
    perception: str, seed: int, crashes: int, speed: float, episodes: int = 150, limit: str = "0.1"
) -> TradeoffRun:
    return TradeoffRun(perception, limit, seed, episodes, crashes, speed, 10.0, "test")


def write_report(path: Path, crashes: list[bool], speed_mps: float, mean_return: float) -> None:
    """A one-preset evaluation report with these episodes' crashes and metrics."""
    import json

    episodes = [{"seed": i, "crashed": c} for i, c in enumerate(crashes)]
    metrics = {"mean_speed_mps": {"value": speed_mps}, "return": {"value": mean_return}}
    report = {"policy": "p", "presets": {"mix": {"episodes": episodes, "metrics": metrics}}}
    path.write_text(json.dumps(report))


def logit(p: float) -> float:
    return math.log(p / (1 - p))


def test_two_groups_give_the_log_odds_ratio_and_its_textbook_standard_error() -> None:
    design = np.array([[1.0, 0.0], [1.0, 1.0]])
    k, n = np.array([30.0, 12.0]), np.array([100.0, 80.0])
    fit = fit_logistic(design, k, n)
    assert fit.coef[0] == pytest.approx(logit(0.30), abs=1e-8)
    assert fit.coef[1] == pytest.approx(logit(12 / 80) - logit(0.30), abs=1e-8)
    # Woolf's standard error of a log odds ratio: sqrt(1/a + 1/b + 1/c + 1/d).
    woolf = math.sqrt(1 / 30 + 1 / 70 + 1 / 12 + 1 / 68)
    assert math.sqrt(fit.covariance[1, 1]) == pytest.approx(woolf, rel=1e-6)
    saturated = 30 * math.log(0.3) + 70 * math.log(0.7) + 12 * math.log(0.15) + 68 * math.log(0.85)
    assert fit.log_likelihood == pytest.approx(saturated, abs=1e-8)


def test_coefficients_are_recovered_from_large_samples() -> None:
    rng = np.random.default_rng(3)
    speed = rng.uniform(10, 20, size=40)
    group = (np.arange(40) % 2).astype(float)
    design = np.column_stack([np.ones(40), speed - 15, group])
    truth = np.array([-3.0, 0.4, -0.7])
    n = np.full(40, 20_000.0)
    k = rng.binomial(20_000, 1 / (1 + np.exp(-(design @ truth)))).astype(float)
    fit = fit_logistic(design, k, n)
    assert np.allclose(fit.coef, truth, atol=0.05)


def test_a_group_without_crashes_drives_its_offset_down_without_nan() -> None:
    design = np.array([[1.0, 0.0], [1.0, 1.0]])
    fit = fit_logistic(design, np.array([10.0, 0.0]), np.array([100.0, 100.0]))
    assert np.all(np.isfinite(fit.coef))
    assert fit.coef[1] < -10
    supremum = 10 * math.log(0.1) + 90 * math.log(0.9)
    assert fit.log_likelihood == pytest.approx(supremum, abs=1e-6)


def test_fit_logistic_refuses_inconsistent_counts() -> None:
    with pytest.raises(ValueError, match="crashes <= episodes"):
        fit_logistic(np.ones((2, 1)), np.array([3.0, 1.0]), np.array([2.0, 5.0]))
    with pytest.raises(ValueError, match=r"\(n, p\)"):
        fit_logistic(np.ones(2), np.array([1.0, 1.0]), np.array([2.0, 5.0]))


def test_chi2_one_degree_of_freedom_known_quantiles() -> None:
    assert chi2_1_sf(3.841458820694124) == pytest.approx(0.05, abs=1e-9)
    assert chi2_1_sf(6.634896601021214) == pytest.approx(0.01, abs=1e-9)
    assert chi2_1_sf(0.0) == 1.0


def test_identical_perceptions_have_no_offset_and_every_test_says_so() -> None:
    speeds, crashes = [15.0, 17.0, 19.0, 20.0], [1, 3, 9, 15]
    runs = [
        run(p, s, c, v)
        for p in ("mcff", "blind")
        for s, (c, v) in enumerate(zip(crashes, speeds, strict=True))
    ]
    result = fit_tradeoff(runs)
    assert result.coef[2] == pytest.approx(0.0, abs=1e-8)
    assert result.odds_ratio == pytest.approx(1.0, abs=1e-8)
    assert result.lr_p == pytest.approx(1.0, abs=1e-6)
    assert result.pairs == 4 and result.sign_flip_exact
    assert result.sign_flip_p == 1.0
    assert result.crash_rate("mcff", 17.0) == pytest.approx(result.crash_rate("blind", 17.0))


def test_slower_and_safer_along_the_same_curve_is_no_perception_effect() -> None:
    # Both perceptions follow one logistic curve in speed; A simply drives slower,
    # so its raw collision rate is far lower while its offset is zero.
    def crashes(speed: float, episodes: int) -> int:
        return round(episodes / (1 + math.exp(-(-4.0 + 0.8 * (speed - 17.0)))))

    n = 1_000_000
    a = [run("mcff", s, crashes(v, n), v, n) for s, v in enumerate([13.0, 14.0, 15.0, 16.0])]
    b = [run("blind", s, crashes(v, n), v, n) for s, v in enumerate([17.0, 18.0, 19.0, 20.0])]
    result = fit_tradeoff(a + b)
    assert sum(r.crashes for r in a) < 0.2 * sum(r.crashes for r in b)
    assert result.coef[2] == pytest.approx(0.0, abs=0.01)
    assert result.coef[1] == pytest.approx(0.8, abs=0.01)


def test_an_offset_at_equal_speed_is_found_and_the_sign_flip_p_is_its_floor() -> None:
    speeds = [15.0, 16.0, 17.0, 18.0, 19.0]
    a = [run("mcff", s, c, v) for s, (c, v) in enumerate(zip([0, 1, 1, 2, 3], speeds, strict=True))]
    b = [
        run("blind", s, c, v)
        for s, (c, v) in enumerate(zip([4, 8, 10, 15, 25], speeds, strict=True))
    ]
    result = fit_tradeoff(a + b)
    assert result.odds_ratio < 0.2
    assert result.odds_ratio_ci[1] < 1.0
    assert result.lr_p < 1e-6
    # Every pair goes A's way: only the observed labelling and its mirror image
    # (all pairs swapped, the same |offset|) reach the observed statistic.
    assert result.sign_flip_p == pytest.approx(2 / 2**5)
    swapped = fit_tradeoff(a + b, a="blind", b="mcff")
    assert swapped.coef[2] == pytest.approx(-result.coef[2], abs=1e-6)
    assert swapped.lr_statistic == pytest.approx(result.lr_statistic, rel=1e-6)


def test_the_offset_does_not_depend_on_where_speed_is_measured_from() -> None:
    a = [run("mcff", s, c, v) for s, (c, v) in enumerate([(1, 14.0), (2, 16.0), (6, 18.0)])]
    b = [run("blind", s, c, v) for s, (c, v) in enumerate([(3, 15.0), (9, 18.0), (20, 20.0)])]
    shifted = [
        TradeoffRun(
            r.perception, r.limit, r.seed, r.episodes, r.crashes, r.mean_speed_mps + 5, 0.0, "t"
        )
        for r in a + b
    ]
    first, second = fit_tradeoff(a + b), fit_tradeoff(shifted)
    assert second.coef[2] == pytest.approx(first.coef[2], abs=1e-8)
    assert second.crash_rate("mcff", 21.0) == pytest.approx(
        first.crash_rate("mcff", 16.0), rel=1e-8
    )


def test_pairs_need_the_same_limit_and_seed() -> None:
    runs = [
        run("mcff", 0, 1, 15.0),
        run("blind", 0, 4, 17.0),
        run("blind", 1, 2, 16.0, limit="0.3"),
    ]
    runs += [run("mcff", 1, 0, 14.0), run("oracle", 0, 0, 18.0)]
    assert fit_tradeoff(runs).pairs == 1


def test_many_pairs_need_a_generator_and_then_sample_relabellings() -> None:
    runs = [run(p, s, c, 15.0 + s % 5) for s in range(17) for p, c in (("mcff", 1), ("blind", 5))]
    with pytest.raises(ValueError, match="pass rng"):
        fit_tradeoff(runs)
    result = fit_tradeoff(runs, rng=np.random.default_rng(0), flips=256)
    assert not result.sign_flip_exact and result.pairs == 17
    assert 1 / 257 <= result.sign_flip_p < 0.05


def test_fit_tradeoff_refuses_missing_sides_and_duplicates() -> None:
    with pytest.raises(ValueError, match="no run of perception 'blind'"):
        fit_tradeoff([run("mcff", 0, 1, 15.0)])
    with pytest.raises(ValueError, match="two runs"):
        fit_tradeoff([run("mcff", 0, 1, 15.0), run("mcff", 0, 2, 16.0), run("blind", 0, 1, 15.0)])
    with pytest.raises(ValueError, match="two perceptions"):
        fit_tradeoff([run("mcff", 0, 1, 15.0)], a="mcff", b="mcff")


def test_run_fields_are_checked() -> None:
    with pytest.raises(ValueError, match="crashes must be in"):
        run("mcff", 0, 151, 15.0)
    with pytest.raises(ValueError, match="episodes must be >= 1"):
        run("mcff", 0, 0, 15.0, episodes=0)
    with pytest.raises(ValueError, match="mean_speed_mps"):
        run("mcff", 0, 0, math.nan)
    with pytest.raises(ValueError, match="limit must be"):
        run("mcff", 0, 0, 15.0, limit="loose")
    with pytest.raises(ValueError, match="limit must be"):
        run("mcff", 0, 0, 15.0, limit="-0.1")


def test_run_table_round_trip_and_errors(tmp_path: Path) -> None:
    path = tmp_path / "runs.csv"
    runs = [run("mcff", 0, 1, 16.7), run("blind", 0, 20, 19.8, limit="none")]
    write_runs(runs, path)
    assert read_runs(path) == runs
    before = path.read_text()
    with pytest.raises(ValueError, match="two runs"):
        write_runs([*runs, runs[0]], path)
    assert path.read_text() == before  # the refused write left the file as it was
    path.write_text(before.replace("16.7", "-1"))
    with pytest.raises(ValueError, match="line 2: mean_speed_mps"):
        read_runs(path)
    path.write_text("perception,seed\nmcff,0\n")
    with pytest.raises(ValueError, match="header must be"):
        read_runs(path)
    with pytest.raises(FileNotFoundError, match="missing.csv"):
        read_runs(tmp_path / "missing.csv")


def test_speed_bands_put_each_run_in_one_band() -> None:
    runs = [
        run("mcff", 0, 1, 10.8),
        run("mcff", 1, 0, 15.0),
        run("blind", 0, 5, 19.8),
        run("blind", 1, 2, 17.0),
    ]
    bands = speed_bands(runs, [15.0, 17.0], ["mcff", "blind"])
    assert bands == [
        {"mcff": (1, 1, 150), "blind": (0, 0, 0)},
        {"mcff": (1, 0, 150), "blind": (0, 0, 0)},
        {"mcff": (0, 0, 0), "blind": (2, 7, 300)},
    ]
    with pytest.raises(ValueError, match="increasing"):
        speed_bands(runs, [17.0, 15.0], ["mcff"])


def test_bench_script_adds_runs_from_reports_and_reports_the_fit(tmp_path: Path) -> None:
    import subprocess
    import sys

    script = Path(__file__).resolve().parents[2] / "studies" / "agent_tradeoff.py"
    eval_dir = tmp_path / "eval"
    eval_dir.mkdir()
    write_report(eval_dir / "mcff_s0.json", [True, False, False, False], 15.0, 9.0)
    write_report(eval_dir / "blind_s0.json", [True, True, False, False], 18.0, 9.0)
    table = tmp_path / "runs.csv"
    write_runs(
        [run("mcff", 0, 1, 19.0, limit="none"), run("blind", 0, 3, 20.0, limit="none")], table
    )
    add = [sys.executable, str(script), "add", "--runs", str(table), "--eval", str(eval_dir)]
    add += ["--limit", "0.1", "--seeds", "0", "--pattern", "{perception}_s{seed}"]
    subprocess.run(add, check=True, capture_output=True)
    runs = read_runs(table)
    assert [(r.perception, r.limit, r.crashes, r.episodes, r.mean_speed_mps) for r in runs[2:]] == [
        ("mcff", "0.1", 1, 4, 15.0),
        ("blind", "0.1", 2, 4, 18.0),
    ]
    before = table.read_text()
    again = subprocess.run(add, capture_output=True, text=True)
    assert again.returncode != 0 and "two runs" in again.stderr
    assert table.read_text() == before
    out = tmp_path / "out"
    report_cmd = [sys.executable, str(script), "report", "--runs", str(table), "--out", str(out)]
    subprocess.run(report_cmd, check=True, capture_output=True)
    text = (out / "tradeoff.md").read_text()
    assert "sign-flip test over 2 pairs (exact)" in text
    assert (out / "tradeoff.png").stat().st_size > 10_000


def test_bench_report_of_unconstrained_runs_only_has_no_constrained_fit(tmp_path: Path) -> None:
    import subprocess
    import sys

    script = Path(__file__).resolve().parents[2] / "studies" / "agent_tradeoff.py"
    table = tmp_path / "runs.csv"
    write_runs(
        [run("mcff", s, 1 + s, 18.0 + s, limit="none") for s in (0, 1)]
        + [run("blind", s, 3, 19.0 + s, limit="none") for s in (0, 1)],
        table,
    )
    out = tmp_path / "out"
    report_cmd = [sys.executable, str(script), "report", "--runs", str(table), "--out", str(out)]
    subprocess.run(report_cmd, check=True, capture_output=True)
    text = (out / "tradeoff.md").read_text()
    assert "## All runs" in text and "sign-flip test over 2 pairs" in text
    assert "Constrained runs only" not in text


def test_dispersion_is_the_pearson_statistic_per_residual_degree_of_freedom() -> None:
    # Two seeds of each perception at one speed, one careful and one reckless:
    # far more spread than binomial noise around one rate.
    runs = [run("mcff", 0, 1, 17.0), run("mcff", 1, 40, 17.0), run("mcff", 2, 3, 15.0)]
    runs += [run("blind", 0, 30, 17.0), run("blind", 1, 2, 17.0), run("blind", 2, 1, 15.0)]
    result = fit_tradeoff(runs)
    pearson = 0.0
    for r in runs:
        p = result.crash_rate(r.perception, r.mean_speed_mps)
        pearson += (r.crashes - r.episodes * p) ** 2 / (r.episodes * p * (1 - p))
    assert result.dispersion == pytest.approx(pearson / (6 - 3), rel=1e-6)
    assert result.dispersion > 5
    assert result.quasi_p == pytest.approx(chi2_1_sf(result.lr_statistic / result.dispersion))
    assert result.quasi_p > result.lr_p
    # Binomial-looking runs are not narrowed below the plain test: dispersion is at least 1.
    tidy = fit_tradeoff(
        [
            run("mcff", 0, 2, 15.0),
            run("mcff", 1, 3, 16.0),
            run("blind", 0, 2, 15.0),
            run("blind", 1, 3, 16.0),
        ]
    )
    assert tidy.dispersion == 1.0 and tidy.quasi_p == pytest.approx(tidy.lr_p)


def _brute_profile_deviance(theta: float, k_a: int, n_a: int, n_b: int, best: float) -> float:
    """2 (best - max over the B logit of the two-group log-likelihood at log OR theta), B
    with no crash, by a dense grid over the B logit (independent of the Newton fit)."""
    beta = np.linspace(-40.0, 5.0, 400_001)
    ll = k_a * (beta + theta) - n_a * np.logaddexp(0, beta + theta) - n_b * np.logaddexp(0, beta)
    return 2.0 * (best - float(ll.max()))


def test_profile_interval_of_a_group_that_never_crashed_is_open_on_one_side() -> None:
    # A: 6 of 150 crash, B: 0 of 300. The log odds ratio's MLE is +inf; the profile
    # likelihood still bounds it below, where the deviance from the supremum is 3.84.
    design = np.array([[1.0, 1.0], [1.0, 0.0]])
    k, n = np.array([6.0, 0.0]), np.array([150.0, 300.0])
    fit = fit_logistic(design, k, n)
    low, high = profile_interval(design, k, n, 1, fit)
    assert high == math.inf
    supremum = 6 * math.log(6 / 150) + 144 * math.log(144 / 150)
    assert fit.log_likelihood == pytest.approx(supremum, abs=1e-6)
    assert _brute_profile_deviance(low, 6, 150, 300, supremum) == pytest.approx(3.8415, abs=2e-3)
    assert 0.5 < low < 3.0  # a few crashes against none: clearly above 0, not by much


def test_profile_interval_matches_wald_with_many_episodes_and_agrees_with_the_lr_test() -> None:
    design = np.array([[1.0, 0.0], [1.0, 1.0]])
    k, n = np.array([3000.0, 1200.0]), np.array([10_000.0, 8_000.0])
    fit = fit_logistic(design, k, n)
    low, high = profile_interval(design, k, n, 1, fit)
    se = math.sqrt(fit.covariance[1, 1])
    assert low == pytest.approx(fit.coef[1] - 1.96 * se, abs=0.01)
    assert high == pytest.approx(fit.coef[1] + 1.96 * se, abs=0.01)
    # 0 lies outside the interval exactly when the likelihood-ratio test rejects at 0.05.
    small_k = np.array([30.0, 18.0])
    small_n = np.array([100.0, 80.0])
    for k2 in (small_k, np.array([30.0, 12.0]), np.array([30.0, 15.0])):
        fit2 = fit_logistic(design, k2, small_n)
        null = fit_logistic(design[:, :1], k2, small_n)
        p = chi2_1_sf(2 * (fit2.log_likelihood - null.log_likelihood))
        lo2, hi2 = profile_interval(design, k2, small_n, 1, fit2)
        assert (lo2 <= 0.0 <= hi2) == (p >= 0.05)


def test_a_blind_group_that_never_crashed_is_reported_separated_without_overflow() -> None:
    # Once an overflow in the Wald interval: a separated fit has a huge standard error.
    speeds = [19.1, 19.0, 19.3, 19.2, 19.4]
    a = [run("mcff", s, c, v) for s, (c, v) in enumerate(zip([6, 0, 2, 1, 0], speeds, strict=True))]
    b = [run("blind", s, 0, v + 0.2) for s, v in enumerate(speeds)]
    result = fit_tradeoff(a + b)
    assert result.separated == "blind"
    assert result.odds_ratio == math.inf
    assert result.odds_ratio_ci == (0.0, math.inf)
    low, high = result.odds_ratio_profile_ci
    assert high == math.inf and 1.0 < low < math.inf
    assert result.odds_ratio_quasi_ci[0] <= low
    swapped = fit_tradeoff(a + b, a="blind", b="mcff")
    assert swapped.odds_ratio == 0.0
    assert swapped.odds_ratio_profile_ci[0] == 0.0
    assert swapped.odds_ratio_profile_ci[1] == pytest.approx(1 / low, rel=1e-3)
    nobody = fit_tradeoff([run("mcff", 0, 0, 19.0), run("blind", 0, 0, 19.2)])
    assert nobody.separated == "mcff and blind" and math.isnan(nobody.odds_ratio)
    assert nobody.odds_ratio_profile_ci == (0.0, math.inf)


def test_add_reports_numbers_runs_without_seeds_after_the_table_and_names_them(
    tmp_path: Path,
) -> None:
    import subprocess
    import sys

    script = Path(__file__).resolve().parents[2] / "studies" / "agent_tradeoff.py"
    write_report(tmp_path / "rule_T2.json", [True, False], 19.0, 4.0)
    write_report(tmp_path / "rule_T3.json", [False] * 3, 18.5, 4.0)
    paths = [str(tmp_path / "rule_T2.json"), str(tmp_path / "rule_T3.json")]
    table = tmp_path / "runs.csv"
    write_runs(
        [run("blind", 4, 1, 20.0, limit="none"), run("mcff", 9, 1, 20.0, limit="none")], table
    )
    command = [sys.executable, str(script), "add-reports", "--runs", str(table), "--perception"]
    subprocess.run([*command, "blind", *paths], check=True, capture_output=True)
    added = read_runs(table)[2:]
    assert [
        (r.perception, r.seed, r.crashes, r.episodes, r.mean_speed_mps, r.source) for r in added
    ] == [
        ("blind", 5, 1, 2, 19.0, "rule_T2.json"),
        ("blind", 6, 0, 3, 18.5, "rule_T3.json"),
    ]
    before = table.read_text()
    missing = subprocess.run(
        [*command, "mcff", str(tmp_path / "none.json")], capture_output=True, text=True
    )
    assert missing.returncode != 0 and "none.json" in missing.stderr
    assert table.read_text() == before
