"""studies/agent_probe.py: one short probe end to end, and what it refuses before any episode."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from agent_probe import main as probe_main  # studies/ is on pytest's path

SCRIPT = Path(__file__).resolve().parents[2] / "studies" / "agent_probe.py"


@pytest.fixture(scope="module")
def policies(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    import gymnasium as gym
    from stable_baselines3 import DQN, PPO

    folder = tmp_path_factory.mktemp("policies")
    blind = folder / "blind_run"
    blind.mkdir()
    env = gym.make("mcff_gym:MCFFDriveOracle-v0")
    try:
        PPO("MultiInputPolicy", env, seed=0, device="cpu").save(folder / "ppo.zip")
        PPO("MultiInputPolicy", env, seed=1, device="cpu").save(blind / "final_model.zip")
        DQN("MultiInputPolicy", env, seed=0, device="cpu", buffer_size=10).save(folder / "dqn.zip")
    finally:
        env.close()
    # As mcff agent train leaves it: the manifest beside the zip names the perception.
    (blind / "manifest.json").write_text(json.dumps({"algo": "ppo", "perception": "blind"}))
    return folder / "ppo.zip", folder / "dqn.zip", blind / "final_model.zip"


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, str(SCRIPT), *args], capture_output=True, text=True, check=False
    )


def test_one_episode_probe_writes_its_table_and_json(
    policies: tuple[Path, Path, Path], tmp_path: Path
) -> None:
    ppo, _, blind = policies
    out = tmp_path / "probe.json"
    args = ["--policies", str(ppo), str(blind), "--labels", "p", "b", "--driver", "idle"]
    args += ["--weather", "fog"]
    done = _run(*args, "--episodes", "1", "--factors", "3", "--json", str(out))
    assert done.returncode == 0, done.stderr
    report = json.loads(out.read_text())
    frames = report["frames"]
    assert frames >= 1 and report["variants"] == ["observed", "widths x3", "blind view"]
    rows = report["policies"]["p"]
    assert set(rows) == {"all", "fog"}
    observed = rows["all"][0]
    assert observed["total_variation"] == 0.0 and abs(sum(observed["probs"]) - 1) < 1e-6
    assert f"| p | all | {frames} |" in done.stdout and f"| p | fog | {frames} |" in done.stdout

    permutation = report["permutation"]
    assert permutation["seed"] == 0
    assert permutation["policies"]["p"]["view"] == "unknown"  # no manifest: as observed
    assert permutation["policies"]["b"]["view"] == "blind"
    names = [r["variant"] for r in permutation["policies"]["b"]["all"]]
    assert names == [
        "observed",
        "permuted widths",
        "permuted NMI",
        "permuted scene MAU, NMI",
        "permuted score",
        "permuted relative velocity",
        "permuted position",
        "permuted ego speed",
    ]
    # The blind policy is shown its own view: the uncertainty it never saw is 0, nothing moves.
    for entry in permutation["policies"]["b"]["all"][:4]:
        assert entry["total_variation"] == 0.0, entry["variant"]
    assert f"| b | blind | all | {frames} |" in done.stdout
    assert f"| p | unknown | fog | {frames} |" in done.stdout

    quantile = report["quantile"]
    assert quantile["quantiles"] == [0.1, 0.9]
    names = [r["variant"] for r in quantile["policies"]["b"]["fog"]]
    assert names[:3] == ["observed", "widths at q0.1", "widths at q0.9"]
    assert names[-1] == "ego speed at q0.9" and len(names) == 11
    for entry in quantile["policies"]["b"]["all"][1:7]:  # widths, NMI, scene: all 0 blind
        assert entry["total_variation"] == 0.0, entry["variant"]


def test_a_dqn_or_missing_policy_and_bad_flags_are_refused_before_any_episode(
    policies: tuple[Path, Path, Path],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    _, dqn, _ = policies
    existing = tmp_path / "probe.json"
    existing.write_text("{}")
    cases = [
        # Without a manifest the zip is read as PPO and refused as not one.
        (["--episodes", "1"], "dqn.zip is not a readable SB3 ppo"),
        (["--labels", "a", "b"], "1 policies but 2 labels"),
        (["--factors", "2,x"], "numbers separated by commas"),
        (["--factors", "-1"], "finite and >= 0"),
        (["--episodes", "0"], "--episodes must be >= 1"),
        (["--quantiles", "0.1,y"], "--quantiles must be numbers"),
        (["--quantiles", "1.5"], "--quantiles must be in [0, 1]"),
        (["--json", str(existing)], "not overwriting"),
    ]
    for args, message in [*cases, (["--policies", str(tmp_path / "none.zip")], "none.zip")]:
        policy = [] if args[0] == "--policies" else ["--policies", str(dqn)]
        with pytest.raises(SystemExit) as exit_info:
            probe_main(policy + args)
        assert exit_info.value.code == 2
        assert message in capsys.readouterr().err, args
    assert existing.read_text() == "{}"
