import csv
import json
import subprocess
import sys

import pytest

from mbplan.cli import main


def test_plan_writes_the_run_directory(tmp_path):
    out = tmp_path / "run"
    code = main(
        [
            "plan", "--env", "mbplan/Cart1D-v0", "--planner", "mppi", "--samples", "200",
            "--horizon", "20", "--episodes", "2", "--seed", "3", "--env-arg", "push=0.2",
            "--out", str(out), "--quiet",
        ]
    )  # fmt: skip
    assert code == 0
    config = json.loads((out / "config.json").read_text())
    assert config["planner"] == "mppi" and config["env_kwargs"] == {"push": 0.2, "target": 1.0}
    summary = json.loads((out / "summary.json").read_text())
    assert len(summary["episode_returns"]) == 2
    assert summary["mean_return"] == pytest.approx(sum(summary["episode_returns"]) / 2)
    assert summary["plan_ms_median"] > 0
    rows = list(csv.DictReader((out / "progress.csv").open()))
    assert [int(r["episode"]) for r in rows] == [0, 1]
    assert (out / "trajectory.png").stat().st_size > 10_000


def test_plan_is_deterministic_for_a_seed(tmp_path):
    def returns(name):
        main(["plan", "--env", "Pendulum-v1", "--planner", "cem", "--samples", "100", "--horizon", "10",
              "--max-steps", "20", "--seed", "1", "--out", str(tmp_path / name), "--quiet"])  # fmt: skip
        return json.loads((tmp_path / name / "summary.json").read_text())["episode_returns"]

    assert returns("a") == returns("b")


def test_open_loop_and_terminal_cost_flags(tmp_path):
    main(["plan", "--env", "mbplan/PointObstacle-v0", "--planner", "icem", "--samples", "100", "--horizon",
          "8", "--terminal-cost", "--max-steps", "5", "--out", str(tmp_path / "t"), "--quiet"])  # fmt: skip
    assert json.loads((tmp_path / "t" / "config.json").read_text())["terminal_cost"] is True
    main(["plan", "--env", "mbplan/Cart1D-v0", "--planner", "random", "--open-loop", "--samples", "50",
          "--out", str(tmp_path / "o"), "--quiet"])  # fmt: skip
    assert json.loads((tmp_path / "o" / "summary.json").read_text())["env_steps"] == 50


@pytest.mark.parametrize(
    "argv, message",
    [
        (["plan", "--env", "Nope-v0"], "unknown env id 'Nope-v0'"),
        (["plan", "--env", "Pendulum-v1", "--terminal-cost"], "no cost-to-go"),
        (["plan", "--env", "Pendulum-v1", "--device", "tpu"], "unknown --device"),
    ],
)
def test_bad_input_gets_a_clear_error(argv, message, tmp_path):
    with pytest.raises(SystemExit, match=message):
        main([*argv, "--out", str(tmp_path / "x"), "--quiet"])


def test_console_script_help():
    result = subprocess.run(
        [sys.executable, "-m", "mbplan.cli", "plan", "--help"], capture_output=True, text=True
    )
    assert result.returncode == 0
    assert "--planner" in result.stdout
