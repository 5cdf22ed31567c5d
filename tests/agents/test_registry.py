"""The agent registry: a package adds an agent through an entry point, and every entry
point (train, sweep, eval, load_trained) finds it."""

import importlib
import json
import sys
from pathlib import Path

import pytest

from mbplan.agents import PETS, RunLoop, agent_named, agents, load_trained, register_agent, registry
from mbplan.cli import main

HILL = ["train", "hill", "--env", "Pendulum-v1"]
PACKAGE = Path(__file__).resolve().parent.parent / "agent_package"


@pytest.fixture
def installed(monkeypatch):
    """The test package on the path, as ``pip install`` would leave it (its dist-info
    declares the entry point); the registry reads the entry points afresh."""
    monkeypatch.syspath_prepend(str(PACKAGE))
    monkeypatch.setenv("PYTHONPATH", f"{PACKAGE}:{':'.join(sys.path)}")  # the sweep's runs too
    importlib.invalidate_caches()
    monkeypatch.setattr(registry, "_loaded_entry_points", False)
    monkeypatch.setattr(registry, "AGENTS", dict(registry.AGENTS))
    yield
    sys.modules.pop("mbplan_hill", None)


def test_mbplans_agents_are_registered_by_name():
    assert {"pets", "pilco", "sac", "mbpo", "vmpc"} <= set(agents())
    assert agent_named("pets") is PETS and PETS.config_class.__name__ == "PETSConfig"
    with pytest.raises(ValueError, match="unknown agent 'nope'; mbplan knows: mbpo, pets, pilco"):
        agent_named("nope")


def test_a_bad_registration_is_refused_in_one_line():
    with pytest.raises(ValueError, match="takes a RunLoop subclass"):
        register_agent(object)  # type: ignore[arg-type]

    class NoName(RunLoop):  # abstract methods do not matter to the registry
        config_class = dict

    with pytest.raises(ValueError, match="needs a name"):
        register_agent(NoName)
    NoName.name = "pets"
    with pytest.raises(ValueError, match="needs a dataclass config_class"):
        register_agent(NoName)
    NoName.config_class = PETS.config_class
    with pytest.raises(ValueError, match="'pets' is already registered .*pick another name"):
        register_agent(NoName)


@pytest.mark.slow
def test_a_packages_agent_runs_through_train_sweep_eval_and_load_trained(installed, tmp_path, capsys):
    assert "hill" in agents()
    run = tmp_path / "run"
    assert main([*HILL, "--episodes", "3", "--out", str(run), "--quiet"]) == 0
    summary = json.loads((run / "summary.json").read_text())
    assert len(summary["episode_returns"]) == 3 and "cpu" in summary
    assert json.loads((run / "run.json").read_text())["command"] == "train hill"
    assert len((run / "progress.csv").read_text().splitlines()) == 4
    # the loop's resume: a longer run continues from the checkpoint, the first rows kept
    assert (
        main(
            [
                "train",
                "hill",
                "--env",
                "Pendulum-v1",
                "--episodes",
                "5",
                "--out",
                str(run),
                "--resume",
                "--quiet",
            ]
        )
        == 0
    )
    longer = json.loads((run / "summary.json").read_text())["episode_returns"]
    assert longer[:3] == summary["episode_returns"] and len(longer) == 5
    # a bad value is refused in one line by the parser made from the package's config
    with pytest.raises(SystemExit):
        main([*HILL, "--noise", "0", "--out", str(tmp_path / "bad")])
    assert "noise must be a number > 0, got 0.0" in capsys.readouterr().err

    agent = load_trained(run)
    assert type(agent).__name__ == "HillClimb" and agent.returns == longer
    capsys.readouterr()
    assert main(["eval", str(run), "--episodes", "2"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == f"{run}: `mbplan train hill` at 5 episodes"
    assert lines[-1].startswith("2 episodes: mean return ")

    sweep = tmp_path / "sweep"
    assert main(["sweep", "--out", str(sweep), "--seeds", "0", "1", "--set", "noise=0.2,0.8", "--quiet",
                 "--", *HILL, "--episodes", "2"]) == 0  # fmt: skip
    table = (sweep / "sweep.csv").read_text().splitlines()
    assert len(table) == 5 and table[0].startswith("setting,")
    with pytest.raises(SystemExit):  # the sweep checks the package's settings before any run
        main(
            [
                "sweep",
                "--out",
                str(tmp_path / "s2"),
                "--set",
                "noise=many",
                "--",
                "train",
                "hill",
                "--env",
                "Pendulum-v1",
            ]
        )
