"""``load_trained``: a finished or running run's agent, read without changing the run."""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from mbplan.agents import MBPO, PETS, PILCO, SAC, SACConfig, ValueMPC, ValueMPCConfig, load_trained
from mbplan.agents.trained import trained_config
from mbplan.cli import main
from mbplan.runs import RunError
from tests.fault_driver import make_agent

VMPC = dict(env="InvertedPendulum-v5", total_steps=40, learning_starts=20, eval_every=20, batch_size=16,
            hidden=(16,), samples=16, iterations=2, horizon=4, proposals=2, threads=1,
            max_steps=20)  # fmt: skip
CLASSES = {"pets": PETS, "sac": SAC, "mbpo": MBPO, "pilco": PILCO, "vmpc": ValueMPC}


def _files(folder) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _weights(agent) -> dict[str, torch.Tensor]:
    """The agent's learned parameters: what a load must bring back."""
    if isinstance(agent, PETS):
        return dict(agent.ensemble.state_dict())
    if isinstance(agent, PILCO):
        return {k: torch.as_tensor(v) for k, v in agent.policy.state_dict().items()}
    out = {f"learner.{k}": v for k, v in agent.learner.state_dict().items() if isinstance(v, torch.Tensor)}
    if isinstance(agent, MBPO):
        out.update({f"ensemble.{k}": v for k, v in agent.ensemble.state_dict().items()})
    return out


def _train(name: str, out):
    if name == "vmpc":
        agent = ValueMPC(ValueMPCConfig(**VMPC), out, quiet=True)
    else:
        agent = make_agent(name, out)
    agent.train()
    return agent


@pytest.fixture(scope="module")
def _sac_once(tmp_path_factory):
    run = tmp_path_factory.mktemp("sac") / "run"
    _train("sac", run)
    return run


@pytest.fixture
def sac_run(_sac_once, tmp_path):
    """A finished tiny SAC run of its own (a copy of one trained once for the module)."""
    return Path(shutil.copytree(_sac_once, tmp_path / "sac_run"))


@pytest.mark.parametrize("name", sorted(CLASSES))
def test_a_finished_run_loads_as_trained_plays_in_mbplan_eval_and_is_left_byte_for_byte(
    name, tmp_path, capsys
) -> None:
    torch.set_num_threads(1)
    run = tmp_path / "run"
    trained = _train(name, run)
    before = _files(run)
    assert "summary.json" in before  # what a resume would delete
    agent = load_trained(run)
    assert type(agent) is CLASSES[name]
    want, got = _weights(trained), _weights(agent)
    assert want.keys() == got.keys() and want
    for key in want:
        torch.testing.assert_close(got[key], want[key], rtol=0, atol=0, msg=key)
    if isinstance(agent, SAC):
        assert agent.steps == trained.steps and agent.evals == trained.evals
        assert len(agent.buffer) == len(trained.buffer)
    assert _files(run) == before

    capsys.readouterr()
    assert main(["eval", str(run), "--episodes", "2"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith(f"{run}: `mbplan train {name}` at ")
    assert [line.split(":")[0] for line in lines[1:3]] == ["episode 0", "episode 1"]
    assert lines[3].startswith("2 episodes: mean return ")
    assert _files(run) == before
    if isinstance(trained, SAC) and not isinstance(trained, ValueMPC):
        # the policy from the run's evaluation starts: the first episodes are its last evaluation
        first = float(lines[1].split("return ")[1].split(",")[0])
        assert first == pytest.approx(trained.evals[-1][1], abs=0.05)
    if isinstance(agent, PILCO):  # a played trial is not data
        n = len(agent.inputs)
        list(agent.play_episodes(2))
        assert len(agent.inputs) == n


def test_a_run_still_being_written_keeps_the_rows_after_its_checkpoint(sac_run) -> None:
    # a run killed (or still going) past its last checkpoint has rows the checkpoint does not
    # hold: a resume drops them, a read must not
    run = sac_run
    (run / "summary.json").unlink()
    with (run / "progress.csv").open("a", newline="") as f:
        header = next(csv.reader((run / "progress.csv").open()))
        csv.writer(f).writerow(["1"] * len(header))
    before = _files(run)
    agent = load_trained(run)
    assert len(agent.evals) == len(list(csv.reader((run / "progress.csv").open()))) - 2
    assert _files(run) == before


def test_the_loaded_agent_acts_and_resumes_as_the_command_would(sac_run) -> None:
    run = sac_run
    agent = load_trained(run)
    assert isinstance(agent, SAC)
    obs, _ = agent.eval_env.reset(seed=0)
    action = agent.learner.act(obs, deterministic=True)
    assert action.shape == (agent.act_dim,) and np.all(np.abs(action) <= 1)
    # the same run continued to a larger budget, from the loaded agent
    agent.config = trained_config(run, SACConfig, total_steps=240)
    summary = agent.train(resume=True)
    assert summary["env_steps"] == 240


def test_what_is_not_a_trained_run_is_refused_in_one_line(tmp_path, sac_run) -> None:
    with pytest.raises(RunError, match="no run.json, so not an mbplan run"):
        load_trained(tmp_path)
    assert main(["plan", "--env", "Pendulum-v1", "--episodes", "1", "--max-steps", "3", "--out",
                 str(tmp_path / "plan"), "--quiet"]) == 0  # fmt: skip
    with pytest.raises(RunError, match=r"holds a `mbplan plan` run, not a trained agent"):
        load_trained(tmp_path / "plan")
    run = sac_run
    empty = tmp_path / "started"
    shutil.copytree(run, empty)
    shutil.rmtree(empty / "checkpoint")
    shutil.rmtree(empty / "checkpoint.old", ignore_errors=True)
    with pytest.raises(RunError, match="holds no checkpoint yet"):
        load_trained(empty)
    newer = tmp_path / "newer"
    shutil.copytree(run, newer)
    config = json.loads((newer / "config.json").read_text())
    (newer / "config.json").write_text(json.dumps({**config, "warp_drive": 1}))
    with pytest.raises(RunError, match="settings this mbplan does not know: warp_drive"):
        load_trained(newer)
    (newer / "config.json").write_text("{not json")
    with pytest.raises(RunError, match="config.json: not JSON"):
        load_trained(newer)


def test_the_episodes_come_from_the_starts_asked_for(tmp_path, sac_run) -> None:
    run = tmp_path / "run"
    _train("pets", run)
    agent = load_trained(run)
    assert isinstance(agent, PETS)
    played = [ep.total for ep in agent.play_episodes(2, seed=500)]
    # a fresh load holds the checkpoint's planner state: the same MPC from the same starts
    assert played == load_trained(run).evaluate(2, seed=500)
    assert played != load_trained(run).evaluate(2, seed=600)
    policy = load_trained(sac_run)
    a, b = list(policy.play_episodes(2, seed=7)), list(policy.play_episodes(2, seed=7))
    np.testing.assert_array_equal(a[1].observations, b[1].observations)
    assert not np.array_equal(a[0].observations[0], a[1].observations[0])


def test_mbplan_eval_refuses_bad_input_in_one_line(tmp_path, sac_run, capsys) -> None:
    run = sac_run
    for argv, words in (
        (["eval", str(run), "--episodes", "0"], "expected an integer >= 1, got 0"),
        (["eval", str(run), "--episodes", "many"], "expected an integer, got 'many'"),
        (["eval", str(tmp_path / "nothing")], "no run.json, so not an mbplan run"),
    ):
        with pytest.raises(SystemExit) as stop:
            main(argv)
        assert stop.value.code == 2
        err = capsys.readouterr().err.strip()
        assert words in err and "\n" not in err and "Traceback" not in err


def test_a_run_on_the_users_own_task_is_evaluated_in_a_fresh_process(tmp_path) -> None:
    # config.json holds only the task's id; the `--env module:attr` of run.json brings it back
    root = Path(__file__).parents[2]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(root)}

    def mbplan(*argv: str) -> subprocess.CompletedProcess:
        cmd = [sys.executable, "-m", "mbplan.cli", *argv]
        return subprocess.run(cmd, cwd=root, env=env, capture_output=True, text=True, timeout=300)

    run = tmp_path / "run"
    trained = mbplan("train", "sac", "--env", "examples.point_mass:TASK", "--steps", "120",
                     "--learning-starts", "60", "--eval-every", "60", "--eval-episodes", "1", "--max-steps",
                     "30", "--hidden", "16", "16", "--out", str(run), "--quiet")  # fmt: skip
    assert trained.returncode == 0, trained.stderr
    got = mbplan("eval", str(run), "--episodes", "1")
    assert got.returncode == 0, got.stderr
    assert "`mbplan train sac` at 120 env steps" in got.stdout and "1 episodes: mean return" in got.stdout
    final = float(csv_rows(run)[-1]["eval_return"])
    assert float(got.stdout.split("episode 0: return ")[1].split(",")[0]) == pytest.approx(final, abs=0.05)
    moved = tmp_path / "elsewhere"  # where the module does not import, one line says so
    moved.mkdir()
    got = subprocess.run([sys.executable, "-m", "mbplan.cli", "eval", str(run)], cwd=moved,
                         env={**env, "PYTHONPATH": str(root / "src")}, capture_output=True, text=True,
                         timeout=300)  # fmt: skip
    assert got.returncode == 2
    assert "was trained on a task of your own" in got.stderr
    assert "cannot import 'examples.point_mass'" in got.stderr
    assert "Traceback" not in got.stderr


def csv_rows(run) -> list[dict[str, str]]:
    with (run / "progress.csv").open(newline="") as f:
        return list(csv.DictReader(f))


def test_a_run_in_a_folder_this_process_cannot_write_is_read_but_not_continued(sac_run, monkeypatch) -> None:
    # a run shared on a read-only mount (simulated: root may write anywhere, so os.access is patched)
    run = sac_run
    writable = os.access
    monkeypatch.setattr(os, "access", lambda p, mode: False if Path(p) == run else writable(p, mode))
    agent = load_trained(run)
    assert isinstance(agent, SAC) and agent.steps == 200
    with pytest.raises(RunError, match=f"--out {run}: {run} is not writable"):
        agent.train(resume=True)


def test_mbplan_eval_plays_a_pets_run_many_envs_at_a_time_with_the_same_returns(tmp_path, capsys) -> None:
    """``--num-envs B`` plays the episodes B at a time through the batched trajectory
    sampling; each episode's controller is seeded by its start, so the returns are the
    same for every B (and an episode the same whichever env plays it)."""
    run = tmp_path / "pets"
    _train("pets", run)
    before = _files(run)
    agent = load_trained(run)
    by_b = {b: [e.total for e in agent.play_episodes(4, seed=3, num_envs=b)] for b in (1, 2, 4)}
    np.testing.assert_allclose(by_b[2], by_b[1], rtol=1e-6)
    np.testing.assert_allclose(by_b[4], by_b[1], rtol=1e-6)
    later = [e.total for e in agent.play_episodes(2, seed=5, num_envs=2)]  # episodes 2 and 3 alone
    np.testing.assert_allclose(later, by_b[1][2:], rtol=1e-6)
    np.testing.assert_allclose(agent.evaluate(2, seed=3, num_envs=2), by_b[1][:2], rtol=1e-6)
    assert main(["eval", str(run), "--episodes", "3", "--num-envs", "2", "--seed", "3"]) == 0
    assert "episode 2: return " in capsys.readouterr().out
    assert _files(run) == before  # read, not changed


def test_eval_many_envs_at_a_time_is_refused_in_one_line_where_the_agent_plays_one(sac_run, capsys) -> None:
    with pytest.raises(SystemExit) as stop:
        main(["eval", str(sac_run), "--num-envs", "2"])
    assert stop.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        "error: --num-envs: `mbplan train sac` runs play one episode at a time "
        "(vector envs play `train pets`, `train vmpc` runs)"
    ]


def test_mbplan_eval_plays_a_vmpc_run_many_envs_at_a_time_as_one_at_a_time(tmp_path, capsys) -> None:
    """A value-guided MPC run's ``mbplan eval --num-envs B``: the episodes of ``--num-envs``
    left out (each episode's fresh controller), over the simulator to the last bit."""
    run = tmp_path / "vmpc"
    _train("vmpc", run)
    before = _files(run)
    assert main(["eval", str(run), "--episodes", "3", "--seed", "2", "--quiet"]) == 0
    one = capsys.readouterr().out
    assert main(["eval", str(run), "--episodes", "3", "--seed", "2", "--num-envs", "2", "--quiet"]) == 0
    assert capsys.readouterr().out == one
    assert _files(run) == before
