"""studies/agent_seeds.py: sides named apart from the text they put in the file name."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "studies" / "agent_seeds.py"


def write_report(path: Path, crashes: list[bool], speed: float) -> None:
    episodes = [{"seed": i, "crashed": c} for i, c in enumerate(crashes)]
    metrics = {
        "collision_rate": {"value": sum(crashes) / len(crashes)},
        "mean_speed_mps": {"value": speed},
        "return": {"value": 9.0},
    }
    path.write_text(json.dumps({"presets": {"mix": {"episodes": episodes, "metrics": metrics}}}))


def test_a_label_can_stand_for_other_text_in_the_pattern(tmp_path: Path) -> None:
    # One run evaluated twice: deterministic (no suffix) and sampled ("_stoch").
    write_report(tmp_path / "run_s0.json", [True, True, True, False], 19.0)
    write_report(tmp_path / "run_s0_stoch.json", [False, True, False, False], 18.0)
    cmd = [sys.executable, str(SCRIPT), "--eval", str(tmp_path), "--seeds", "0"]
    cmd += [
        "--pattern",
        "run_s{seed}{perception}",
        "--a",
        "sampled=_stoch",
        "--b",
        "deterministic=",
    ]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    assert "sampled collisions" in out and "deterministic collisions" in out
    # Episodes 0 and 2 crashed deterministically only; none crashed sampled only.
    assert "| 0 | 0.25 | 18.0 | 9.00 | 0.75 | 19.0 | 9.00 | 0 / 2 |" in out
    same = subprocess.run(
        [*cmd[:-4], "--a", "x=_stoch", "--b", "x="], capture_output=True, text=True
    )
    assert same.returncode == 2 and "two different" in same.stderr


def write_mix_report(path: Path, episodes: list[tuple[str, bool, float]]) -> None:
    """A weather-mix report from (weather, crashed, mean speed) per episode."""
    rows = [
        {"seed": i, "weather": w, "crashed": c, "mean_speed_mps": v}
        for i, (w, c, v) in enumerate(episodes)
    ]
    crashes = [c for _, c, _ in episodes]
    metrics = {
        "collision_rate": {"value": sum(crashes) / len(crashes)},
        "mean_speed_mps": {"value": sum(v for *_, v in episodes) / len(episodes)},
        "return": {"value": 9.0},
    }
    path.write_text(json.dumps({"presets": {"mix": {"episodes": rows, "metrics": metrics}}}))


def test_by_weather_pools_the_seeds_episodes_per_drawn_weather(tmp_path: Path) -> None:
    # Two seeds; the same episode seeds draw the same weather for both perceptions.
    draws = ["fog", "clear", "fog"]
    a = {0: [True, False, False], 1: [True, False, True]}
    b = {0: [False, False, True], 1: [True, True, False]}
    for seed in (0, 1):
        speeds_a = [10.0 + seed, 20.0, 12.0]
        write_mix_report(
            tmp_path / f"mcff_s{seed}.json", list(zip(draws, a[seed], speeds_a, strict=True))
        )
        write_mix_report(
            tmp_path / f"blind_s{seed}.json", list(zip(draws, b[seed], [18.0] * 3, strict=True))
        )
    cmd = [sys.executable, str(SCRIPT), "--eval", str(tmp_path), "--seeds", "0,1"]
    cmd += ["--pattern", "{perception}_s{seed}"]
    plain = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    assert "By the weather drawn" not in plain
    # Collision rates 1/3 against 1/3 (seed 0) and 2/3 against 2/3 (seed 1): no difference.
    assert "t = 0.00 (1 df), two-sided p = 1; exact sign-flip p = 1 (its floor 0.5)." in plain
    out = subprocess.run([*cmd, "--by-weather"], check=True, capture_output=True, text=True)
    rows = {line.split(" | ")[0].lstrip("| "): line for line in out.stdout.splitlines()}
    # fog: mcff crashed in 3 of 4 (s0 ep0, s1 ep0 and ep2) at (10 + 12 + 11 + 12) / 4 m/s;
    # blind in 2 of 4 (s0 ep2, s1 ep0); only mcff s0 ep0 and s1 ep2, only blind s0 ep2.
    assert rows["fog"] == "| fog | 3 / 4 | 11.2 | 2 / 4 | 18.0 | 2 / 1 | 1 |"
    # clear: only blind crashed, in seed 1.
    assert rows["clear"] == "| clear | 0 / 2 | 20.0 | 1 / 2 | 18.0 | 0 / 1 | 1 |"


def test_by_weather_refuses_episodes_without_their_weather(tmp_path: Path) -> None:
    for side in ("mcff", "blind"):
        write_report(tmp_path / f"{side}_s0.json", [True, False], 19.0)
    cmd = [sys.executable, str(SCRIPT), "--eval", str(tmp_path), "--seeds", "0"]
    cmd += ["--pattern", "{perception}_s{seed}", "--by-weather"]
    result = subprocess.run(cmd, capture_output=True, text=True)
    assert result.returncode == 2 and "needs the weather each episode drew" in result.stderr
