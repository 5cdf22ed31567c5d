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
    # the first plan of the run, one-off costs included, beside the steady state (which it usually exceeds)
    assert summary["first_plan_ms"] > 0 and summary["first_plan_ms"] >= 0.5 * summary["plan_ms_median"]
    rows = list(csv.DictReader((out / "progress.csv").open()))
    assert [int(r["episode"]) for r in rows] == [0, 1]
    assert (out / "trajectory.png").stat().st_size > 10_000


def test_plan_is_deterministic_for_a_seed(tmp_path):
    def returns(name):
        main(["plan", "--env", "Pendulum-v1", "--planner", "cem", "--samples", "100", "--horizon", "10",
              "--max-steps", "20", "--seed", "1", "--out", str(tmp_path / name), "--quiet"])  # fmt: skip
        return json.loads((tmp_path / name / "summary.json").read_text())["episode_returns"]

    assert returns("a") == returns("b")


def test_the_seed_reaches_the_env_and_the_planner(tmp_path):
    # a command line that ignored --seed would give one return for every seed
    def ret(seed):
        out = tmp_path / f"s{seed}"
        main(["plan", "--env", "Pendulum-v1", "--planner", "mppi", "--samples", "50", "--horizon", "8",
              "--max-steps", "10", "--seed", str(seed), "--out", str(out), "--quiet"])  # fmt: skip
        return json.loads((tmp_path / f"s{seed}" / "summary.json").read_text())["episode_returns"]

    assert len({tuple(ret(s)) for s in (0, 1, 2)}) == 3


def test_the_terminal_cost_and_open_loop_flags_change_what_the_controller_does(tmp_path):
    def mean_return(name, *flags, env="mbplan/PointObstacle-v0", extra=()):
        main(["plan", "--env", env, "--planner", "cem", "--samples", "100", "--episodes", "2",
              *extra, *flags, "--out", str(tmp_path / name), "--quiet"])  # fmt: skip
        return json.loads((tmp_path / name / "summary.json").read_text())["mean_return"]

    # a 6-step horizon sees no way round the wall; the cost-to-go V(x_H) does
    short = ["--horizon", "6", "--max-steps", "40"]
    assert mean_return("v", "--terminal-cost", extra=short) > mean_return("no_v", extra=short) + 5
    # under pushes, the open-loop plan drifts off the target; MPC re-aims
    pushed = ["--env-arg", "push=1.0", "--horizon", "20"]
    closed = mean_return("closed", env="mbplan/Cart1D-v0", extra=pushed)
    assert closed > mean_return("open", "--open-loop", env="mbplan/Cart1D-v0", extra=pushed) + 5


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
        (["plan", "--env", "Pendulum-v1", "--device", "tpu"], "device must be cpu, cuda or cuda:N"),
        # an env setting is named with what the env wants, before any env is built
        (
            ["plan", "--env", "Pendulum-v1", "--env-arg", "g=abc"],
            r"g='abc': Pendulum-v1's g is a number \(default 10.0\)",
        ),
        (
            ["plan", "--env", "Pendulum-v1", "--env-arg", "gravity=9"],
            r"has no setting 'gravity' \(it has: .*\bg\b",
        ),
        (["plan", "--env", "mbplan/Cart1D-v0", "--env-arg", "push=true"], "Cart1D-v0's push is a number"),
        (
            ["plan", "--env", "Hopper-v5", "--model", "simulator", "--env-arg", "terminate_when_unhealthy=1"],
            "terminate_when_unhealthy is true or false",
        ),
    ],
)
def test_bad_input_gets_a_clear_error(argv, message, tmp_path):
    with pytest.raises(SystemExit, match=message):
        main([*argv, "--out", str(tmp_path / "x"), "--quiet"])
    assert not (tmp_path / "x").exists()  # refused before the run folder is made


def test_env_settings_the_env_takes_pass_the_check():
    from mbplan.tasks import check_env_kwargs

    check_env_kwargs("Pendulum-v1", {"g": 9})  # an int where the default is a float
    check_env_kwargs("mbplan/Cart1D-v0", {"push": 0.0, "target": 2})
    check_env_kwargs("Hopper-v5", {"terminate_when_unhealthy": False, "healthy_z_range": [0.5, 2.0]})
    check_env_kwargs("NotRegistered-v0", {"anything": "goes"})  # left to its own constructor


def test_console_script_help():
    result = subprocess.run(
        [sys.executable, "-m", "mbplan.cli", "plan", "--help"], capture_output=True, text=True
    )
    assert result.returncode == 0
    assert "--planner" in result.stdout


TINY_PETS = [
    "--episodes",
    "1",
    "--max-steps",
    "5",
    "--population",
    "20",
    "--iterations",
    "1",
    "--horizon",
    "3",
]


def _plan(out, *extra):
    return main(["plan", "--env", "Pendulum-v1", "--planner", "random", "--samples", "20", "--horizon", "5",
                 "--max-steps", "5", "--out", str(out), "--quiet", *extra])  # fmt: skip


def test_a_command_writes_only_into_a_new_or_empty_folder_or_its_own_run(tmp_path, capsys):
    # the case: a plan into a training run's folder overwrote its record
    run = tmp_path / "pets"
    main(["train", "pets", "--env", "Pendulum-v1", *TINY_PETS, "--out", str(run), "--quiet"])
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    with pytest.raises(SystemExit, match=r"already holds a `mbplan train pets` run .*pass another --out"):
        _plan(run)
    assert {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()} == before  # untouched
    marker = json.loads((run / "run.json").read_text())
    assert marker["command"] == "train pets" and marker["mbplan_version"]
    # resuming with another command is refused by name, and so is training over it
    with pytest.raises(SystemExit, match=r"holds a `mbplan train pets` run, not `mbplan train sac`"):
        main(["train", "sac", "--env", "Pendulum-v1", "--out", str(run), "--resume", "--quiet"])
    with pytest.raises(SystemExit, match="pass --resume to continue it"):
        main(["train", "pets", "--env", "Pendulum-v1", "--episodes", "2", "--out", str(run), "--quiet"])
    # a plan twice into one folder: the second is refused
    assert _plan(tmp_path / "plan") == 0
    with pytest.raises(SystemExit, match="already holds a `mbplan plan` run"):
        _plan(tmp_path / "plan")
    # a folder of someone else's files is not a run
    other = tmp_path / "mine"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    with pytest.raises(SystemExit, match=r"already holds files \(notes.txt\)"):
        _plan(other)
    with pytest.raises(SystemExit, match=r"holds files but no mbplan run \(notes.txt\)"):
        main(["train", "pets", "--env", "Pendulum-v1", "--out", str(other), "--resume", "--quiet"])
    assert (other / "notes.txt").read_text() == "keep me" and len(list(other.iterdir())) == 1
    # an empty folder is fine, and --resume on a new folder starts the run
    (tmp_path / "empty").mkdir()
    assert _plan(tmp_path / "empty") == 0
    main(["train", "pets", "--env", "Pendulum-v1", *TINY_PETS, "--out", str(tmp_path / "new"), "--resume"])
    assert "no checkpoint in" in capsys.readouterr().err
    assert json.loads((tmp_path / "new" / "summary.json").read_text())["episodes"] == 1


@pytest.mark.parametrize("command", ["plan", "pets", "sac", "mbpo", "pilco", "demo"])
def test_an_out_that_cannot_be_a_folder_is_refused_in_one_line_before_any_work(command, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    argv = {
        "plan": ["plan", "--env", "Pendulum-v1"],
        "pets": ["train", "pets", "--env", "Pendulum-v1"],
        "sac": ["train", "sac", "--env", "Pendulum-v1"],
        "mbpo": ["train", "mbpo", "--env", "Pendulum-v1"],
        "pilco": ["train", "pilco", "--env", "mbplan/CartPoleSwingUp-v0"],
        "demo": ["demo", "cem"],
    }[command]
    with pytest.raises(SystemExit, match=r"file is not a folder, so none can be made there"):
        main(
            [*argv, "--out", str(blocker / "x"), "--quiet"]
            if command != "demo"
            else [*argv, "--out", str(blocker / "x")]
        )
    with pytest.raises(SystemExit, match=r"is a file, not a folder"):
        main(
            [*argv, "--out", str(blocker), "--quiet"] if command != "demo" else [*argv, "--out", str(blocker)]
        )
    assert blocker.read_text() == ""
