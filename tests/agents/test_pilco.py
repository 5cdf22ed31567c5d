"""The PILCO loop: files, checkpoints, resume, and its CLI."""

import csv
import json

import pytest

from mbplan.agents import PILCO, PILCOConfig
from mbplan.cli import main
from mbplan.runs import load_state

SMALL = dict(horizon=10, basis_functions=5, opt_iterations=3, gp_iterations=20)


def test_a_short_run_writes_everything(tmp_path):
    out = tmp_path / "run"
    summary = PILCO(PILCOConfig(trials=2, seed=0, **SMALL), out, quiet=True).train()
    for key in ("solved", "trials_to_solve", "experience_s", "wall_s", "trial_costs"):
        assert key in summary
    assert len(summary["trial_costs"]) == 3  # the random trial and two policy trials
    assert summary["experience_s"] == pytest.approx(3 * 10 * 0.1)
    rows = list(csv.DictReader((out / "progress.csv").open()))
    assert [int(r["trial"]) for r in rows] == [0, 1, 2]
    assert float(rows[1]["opt_s"]) > 0 and float(rows[1]["gp_s"]) > 0
    assert (out / "trial_01.png").stat().st_size > 10_000
    assert (out / "checkpoint" / "state.pt").exists()


def test_resume_continues_with_every_transition(tmp_path):
    out = tmp_path / "run"
    first = PILCO(PILCOConfig(trials=1, seed=1, **SMALL), out, quiet=True)
    first.train()
    data = load_state(out / "checkpoint" / "state.pt")["inputs"]
    assert len(data) == 2
    again = PILCO(PILCOConfig(trials=3, seed=1, **SMALL), out, quiet=True)
    summary = again.train(resume=True)
    assert len(summary["trial_costs"]) == 4
    trials = [ln.split(",")[0] for ln in (out / "progress.csv").read_text().splitlines()]
    assert trials == ["trial", "0", "1", "2", "3"]  # the first run's rows kept, then the rest
    assert len(again.inputs) == 4
    for old, new in zip(data, again.inputs[:2], strict=True):
        assert (old == new).all()  # nothing collected before the stop was lost or changed
    # and the resumed run is the uninterrupted one: the same data and the same trials
    whole = PILCO(PILCOConfig(trials=3, seed=1, **SMALL), tmp_path / "whole", quiet=True)
    assert whole.train()["trial_costs"] == summary["trial_costs"]
    assert len(whole.inputs) == len(again.inputs)
    for a, b in zip(whole.inputs, again.inputs, strict=True):
        assert (a == b).all()
    with pytest.raises(ValueError, match="already holds a `mbplan train"):
        PILCO(PILCOConfig(trials=3, seed=1, **SMALL), out, quiet=True).train()
    with pytest.raises(ValueError, match="changed settings"):
        PILCO(PILCOConfig(trials=3, seed=2, **SMALL), out, quiet=True).train(resume=True)


def test_the_pendulum_starts_hanging_down(tmp_path):
    agent = PILCO(PILCOConfig(env="Pendulum-v1", trials=1, seed=0, **SMALL), tmp_path, quiet=True)
    real = agent.rollout(random=True)
    assert abs(real["states"][0][0] - 3.14159) < 0.5  # theta = pi is down in Gymnasium's pendulum
    assert real["costs"][0] > 0.9


def test_cli_and_its_errors(tmp_path):
    out = tmp_path / "cli"
    main(["train", "pilco", "--env", "mbplan/CartPoleSwingUp-v0", "--trials", "1", "--horizon", "8",
          "--basis-functions", "4", "--opt-iterations", "2", "--out", str(out), "--quiet"])  # fmt: skip
    assert json.loads((out / "summary.json").read_text())["trials"] == 1
    with pytest.raises(SystemExit, match="PILCO needs a task with a pilco_spec .* 'HalfCheetah-v5' has none"):
        main(["train", "pilco", "--env", "HalfCheetah-v5", "--out", str(tmp_path / "x"), "--quiet"])
