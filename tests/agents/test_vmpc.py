"""Value-guided MPC: the agent over the simulator and over a learned ensemble, its figures, resume."""

from __future__ import annotations

import csv
import importlib
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from mbplan.agents import ValueMPC, ValueMPCConfig
from mbplan.cli import main
from mbplan.rollout import SequenceRolloutCost, TrajectorySampler
from mbplan.settings import SettingError
from mbplan.value import TDValue

SIM = dict(env="InvertedPendulum-v5", total_steps=60, learning_starts=20, eval_every=30, batch_size=16,
           hidden=(16,), samples=16, iterations=2, horizon=4, proposals=3, threads=1,
           max_steps=30)  # fmt: skip
ENS = dict(env="mbplan/Cart1D-v0", model="ensemble", total_steps=40, learning_starts=10, eval_every=20,
           batch_size=16, hidden=(16,), samples=16, iterations=2, horizon=4, proposals=2, model_every=10,
           ensemble_size=2, model_hidden=16, model_depth=1, model_epochs=3, particles=2)  # fmt: skip


def rows(path) -> list[dict[str, str]]:
    return list(csv.DictReader(open(path / "progress.csv")))


def test_over_the_simulator_it_plans_with_the_critic_and_the_policy(tmp_path) -> None:
    agent = ValueMPC(ValueMPCConfig(**SIM), tmp_path / "run", quiet=True)
    rollout = agent.mpc.rollout
    assert isinstance(rollout, SequenceRolloutCost)
    assert rollout.terminal_cost is not None and rollout.discount == agent.config.gamma
    assert agent.mpc.proposals is not None
    summary = agent.train()
    assert summary["env_steps"] == 60 and len(summary["eval_returns"]) == 2
    got = rows(tmp_path / "run")
    for row in got:
        for key in (
            "eval_return",
            "policy_return",
            "value_predicted",
            "value_realised",
            "eval_proposal_share",
        ):
            assert np.isfinite(float(row[key])), key
        assert 0.0 <= float(row["eval_proposal_share"]) <= 1.0
        assert 1 <= float(row["eval_length"]) <= SIM["max_steps"]
    # MPC collected the data after learning_starts: actions inside [-1, 1], not only the random ones
    data = agent.buffer.get()
    assert len(data.action) == 60 and np.abs(data.action).max() <= 1.0


def test_the_ablations_switch_the_value_and_the_proposals_off(tmp_path) -> None:
    plain = ValueMPC(ValueMPCConfig(**{**SIM, "value": False, "proposals": 0}), tmp_path / "a", quiet=True)
    assert plain.mpc.rollout.terminal_cost is None and plain.mpc.proposals is None
    value_only = ValueMPC(ValueMPCConfig(**{**SIM, "proposals": 0}), tmp_path / "b", quiet=True)
    assert value_only.mpc.rollout.terminal_cost is not None and value_only.mpc.proposals is None


def _reset_state(agent: ValueMPC) -> tuple[torch.Tensor, torch.Tensor]:
    """The physics state ``(1, nstate)`` of the agent's env reset with seed 0, and its observation."""
    agent.env.reset(seed=0)
    physics = torch.as_tensor(agent.sim.get_state(agent.env)).unsqueeze(0)
    return physics, torch.as_tensor(agent.task.observation(physics), dtype=torch.float32)


def test_the_value_is_the_critics_on_the_observation_of_the_reached_state(tmp_path) -> None:
    agent = ValueMPC(ValueMPCConfig(**SIM), tmp_path / "run", quiet=True)
    physics, obs = _reset_state(agent)
    with torch.no_grad():
        a, _ = agent.learner.actor(obs, deterministic=True)
        q1, q2 = agent.learner.critic(obs, a)
    v = agent.mpc.rollout.terminal_cost(physics)
    assert float(v[0]) == pytest.approx(-float(torch.minimum(q1, q2)[0]), rel=1e-5)


def test_over_a_learned_ensemble(tmp_path) -> None:
    agent = ValueMPC(ValueMPCConfig(**ENS), tmp_path / "run", quiet=True)
    assert isinstance(agent.mpc.rollout, TrajectorySampler)
    agent.train()
    got = rows(tmp_path / "run")
    assert [int(r["env_steps"]) for r in got] == [20, 40]
    assert int(got[-1]["model_fits"]) >= 2 and np.isfinite(float(got[-1]["model_holdout_mse"]))


TD = {**SIM, "value_fit": "td", "value_members": 2, "value_hidden": 8, "value_steps": 3}


def test_the_td_value_is_fitted_on_the_data_and_bootstraps_the_horizon(tmp_path) -> None:
    agent = ValueMPC(ValueMPCConfig(**TD), tmp_path / "run", quiet=True)
    assert isinstance(agent.td, TDValue) and agent.td.members == 2
    before = [p.detach().clone() for p in agent.td.net.parameters()]
    seen = []
    n_step = agent.buffer.n_step
    agent.buffer.n_step = lambda p, n, gamma: (seen.append((len(p), n, gamma)), n_step(p, n, gamma))[1]
    agent.train()
    # one TD update per env step from learning_starts on, on value_steps-step targets,
    # batch_size rows for each member
    assert agent.td.updates == TD["total_steps"] - TD["learning_starts"] + 1
    assert set(seen) == {(TD["batch_size"] * 2, 3, agent.config.gamma)} and len(seen) == agent.td.updates
    assert not torch.equal(before[0], next(agent.td.net.parameters()))
    physics, obs = _reset_state(agent)
    vs = agent.td.members_value(obs)
    want = vs.mean(0) - vs.std(0, unbiased=False)
    got = agent.mpc.rollout.terminal_cost(physics)
    assert float(got[0]) == pytest.approx(-float(want[0]), rel=1e-5)
    row = rows(tmp_path / "run")[-1]
    assert np.isfinite(float(row["value_predicted"]))


def test_over_a_learned_ensemble_the_td_value_reads_its_states_as_they_are(tmp_path) -> None:
    agent = ValueMPC(
        ValueMPCConfig(**{**ENS, "value_fit": "td", "value_members": 3}), tmp_path / "r", quiet=True
    )
    value = agent.mpc.rollout.terminal_cost
    assert isinstance(value, TDValue) and value.observe is None and value.net is agent.td.net
    x = torch.randn(4, 2)
    vs = agent.td.members_value(x)
    torch.testing.assert_close(value(x), -(vs.mean(0) - vs.std(0, unbiased=False)))


def test_explore_noise_perturbs_the_training_actions_by_its_std_and_not_the_evaluations(tmp_path) -> None:
    noisy = ValueMPC(ValueMPCConfig(**{**TD, "explore_noise": 0.3}), tmp_path / "n", quiet=True)
    plain = ValueMPC(ValueMPCConfig(**TD), tmp_path / "p", quiet=True)
    obs, _ = plain.env.reset(seed=0)
    noisy.env.reset(seed=0)  # the plan starts from the env's physics state
    planned, perturbed = [], []
    for _ in range(40):  # same planner seeds: the plans agree, the noise is the difference
        planned.append(plain._act(obs))
        perturbed.append(noisy._act(obs))
    gap = np.array(perturbed) - np.array(planned)
    inside = np.abs(np.array(perturbed)) < 1.0  # clipping shrinks the gap at the bounds
    assert 0.2 < gap[inside].std() < 0.4
    with pytest.raises(SettingError, match="explore_noise"):
        ValueMPCConfig(**{**TD, "explore_noise": -0.1})
    drawn = noisy.rng.bit_generator.state
    noisy._evaluate()  # the evaluation plays the plan's own actions: no noise drawn
    assert noisy.rng.bit_generator.state == drawn


def test_explore_optimism_trains_with_the_optimistic_value_and_evaluates_with_the_pessimistic(
    tmp_path,
) -> None:
    agent = ValueMPC(ValueMPCConfig(**{**TD, "explore_optimism": 2.0}), tmp_path / "o", quiet=True)
    agent.train()  # the members differ once fitted
    physics, obs = _reset_state(agent)
    vs = agent.td.members_value(obs)
    mean, std = vs.mean(0), vs.std(0, unbiased=False)
    assert float(std[0]) > 0
    trained = agent.mpc.rollout.terminal_cost
    assert trained.net is agent.td.net  # a view: it follows the training
    assert float(trained(physics)[0]) == pytest.approx(-float(mean[0] + 2.0 * std[0]), rel=1e-5)
    planner = agent.make_planner(0)
    evaluating = agent._make_mpc(planner, agent.eval_sim, torch.Generator().manual_seed(0), 0)
    assert float(evaluating.rollout.terminal_cost(physics)[0]) == pytest.approx(
        -float(mean[0] - std[0]), rel=1e-5
    )
    with pytest.raises(SettingError, match="explore_optimism"):
        ValueMPCConfig(**{**TD, "explore_optimism": -1.0})
    assert json.loads((tmp_path / "o" / "config.json").read_text())["explore_optimism"] == 2.0


@pytest.mark.parametrize(
    "base",
    [SIM, ENS, TD, {**TD, "explore_noise": 0.2}, {**TD, "explore_optimism": 1.0}],
    ids=["simulator", "ensemble", "td", "noise", "optimism"],
)
def test_resume_equals_an_uninterrupted_run(tmp_path, base) -> None:
    whole = ValueMPC(ValueMPCConfig(**base), tmp_path / "whole", quiet=True).train()
    half = base["total_steps"] // 2
    ValueMPC(ValueMPCConfig(**{**base, "total_steps": half}), tmp_path / "split", quiet=True).train()
    rest = ValueMPC(ValueMPCConfig(**base), tmp_path / "split", quiet=True).train(resume=True)
    assert rest["eval_returns"] == whole["eval_returns"]
    a = [r["value_predicted"] for r in rows(tmp_path / "whole")]
    b = [r["value_predicted"] for r in rows(tmp_path / "split")]
    assert a == b


def test_a_model_the_task_cannot_give_is_refused_in_one_line(tmp_path, capsys) -> None:
    with pytest.raises(SettingError, match="model simulator needs a MuJoCo task"):
        ValueMPC(ValueMPCConfig(env="mbplan/Cart1D-v0"), tmp_path / "a", quiet=True)
    with pytest.raises(SettingError, match="cannot be read from a physics state"):
        ValueMPC(ValueMPCConfig(env="Reacher-v5"), tmp_path / "b", quiet=True)
    with pytest.raises(SystemExit) as err:
        main(["train", "vmpc", "--env", "mbplan/Cart1D-v0", "--out", str(tmp_path / "c"), "--quiet"])
    assert err.value.code == 2
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "MuJoCo" in lines[0]


def test_cli(tmp_path) -> None:
    out = tmp_path / "cli"
    main(["train", "vmpc", "--env", "InvertedPendulum-v5", "--steps", "30", "--learning-starts", "20",
          "--eval-every", "30", "--samples", "8", "--horizon", "3", "--proposals", "2", "--hidden", "8",
          "--max-steps", "20", "--out", str(out), "--quiet"])  # fmt: skip
    summary = json.loads((out / "summary.json").read_text())
    assert summary["env_steps"] == 30 and np.isfinite(summary["final_return"])


def test_hoppers_profile_is_the_measured_setting_and_a_users_flags_win(tmp_path, capsys) -> None:
    from mbplan.settings import TaskSettings
    from mbplan.tasks import HopperTask, Task

    hopper = ValueMPCConfig.for_env("Hopper-v5")
    for name, value in HopperTask().settings_for("vmpc").items():
        assert getattr(hopper, name) == value
    assert (hopper.value_fit, hopper.horizon, hopper.explore_optimism) == ("td", 5, 1.0)
    assert ValueMPCConfig.for_env("Hopper-v5", horizon=8, explore_optimism=None).horizon == 8
    assert ValueMPCConfig.for_env("Hopper-v5", explore_optimism=0.0).explore_optimism == 0.0
    assert ValueMPCConfig.for_env("InvertedPendulum-v5") == ValueMPCConfig()  # no profile: the dataclass's
    mine = Task.from_functions("Hopper-v5", cost=lambda x, u, y: x[:, 0], env_id="my/Hop-v0",
                               settings=[TaskSettings("vmpc", horizon=7)])  # fmt: skip
    assert mine.settings_for("vmpc") == {"horizon": 7}
    with pytest.raises(ValueError, match="unknown env id 'Nope-v0'") as err:
        ValueMPCConfig.for_env("Nope-v0")
    assert "--reward" not in str(err.value)  # vmpc cannot learn a reward: no such way out
    # the command line fills what is not given from the profile and records it
    out = tmp_path / "hop"
    main(["train", "vmpc", "--env", "Hopper-v5", "--steps", "4", "--learning-starts", "3",
          "--eval-every", "4", "--samples", "8", "--hidden", "8", "--value-hidden", "8", "--batch-size", "2",
          "--max-steps", "3", "--threads", "1", "--out", str(out), "--quiet"])  # fmt: skip
    config = json.loads((out / "config.json").read_text())
    chosen = (config["horizon"], config["samples"], config["explore_optimism"], config["value_fit"])
    assert chosen == (5, 8, 1.0, "td")
    with pytest.raises(SystemExit) as stop:
        main(["train", "vmpc", "--env", "Nope-v0", "--out", str(tmp_path / "n"), "--quiet"])
    assert stop.value.code == 2
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "unknown env id 'Nope-v0'" in lines[0]


def _files(folder) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_the_play_benchmark_reads_a_finished_run_without_changing_it(tmp_path, monkeypatch) -> None:
    # loading a checkpoint to train is a resume, which drops the summary and later rows:
    # the benchmark that replays a run's controller must read it without that
    monkeypatch.syspath_prepend(str(Path(__file__).parents[2] / "benchmarks"))
    play = importlib.import_module("vmpc_play")
    ValueMPC(ValueMPCConfig(**TD), tmp_path / "run", quiet=True).train()
    before = _files(tmp_path / "run")
    assert "summary.json" in before
    agent = play.load_run(tmp_path / "run")
    assert agent.steps == TD["total_steps"]
    episode = agent.play_mpc(agent.evaluation_mpc(0), agent.eval_seed)
    assert 0 < len(episode.rewards) <= TD["max_steps"]
    assert _files(tmp_path / "run") == before


@pytest.mark.parametrize("base", [SIM, ENS], ids=["simulator", "ensemble"])
def test_eval_many_envs_at_a_time_plays_the_one_at_a_time_episodes(tmp_path, base) -> None:
    """``play_episodes(num_envs=B)`` (``mbplan eval --num-envs``): each episode's
    controller is seeded as its fresh one-at-a-time controller, so the returns are the
    same episodes (over the simulator to the last bit: its physics is per state)."""
    agent = ValueMPC(ValueMPCConfig(**base), tmp_path / "run", quiet=True)
    agent.train()
    one = list(agent.play_episodes(3, seed=5))
    many = list(agent.play_episodes(3, seed=5, num_envs=2))
    assert [ep.total for ep in many] == [ep.total for ep in one]
    for a, b in zip(one, many, strict=True):
        if base is SIM:
            assert np.array_equal(a.actions, b.actions)
        else:  # the ensemble's products over 2 states' rows may round a last bit otherwise
            np.testing.assert_allclose(b.actions, a.actions, rtol=1e-4, atol=1e-5)
    assert not np.array_equal(one[0].actions, one[1].actions)  # each its own controller's


@pytest.mark.parametrize("base", [SIM, {**ENS, "total_steps": 20}], ids=["simulator", "ensemble"])
def test_evaluations_over_vector_envs_play_the_same_first_episode(tmp_path, base) -> None:
    """``eval_num_envs``: each evaluation's episodes are played B at a time; its first
    episode's controller is seeded as the one-at-a-time evaluation's, so with one episode
    per evaluation the figures are the same, bit for bit; with more, every figure is there."""
    plain = ValueMPC(ValueMPCConfig(**base), tmp_path / "a", quiet=True)
    plain.train()
    vector = ValueMPC(ValueMPCConfig(**base, eval_num_envs=1), tmp_path / "b", quiet=True)
    vector.train()
    a, b = rows(tmp_path / "a"), rows(tmp_path / "b")
    keys = ("eval_return", "eval_length", "value_predicted", "value_realised", "eval_proposal_share")
    assert [[r[k] for k in keys] for r in a] == [[r[k] for k in keys] for r in b]
    three = ValueMPC(ValueMPCConfig(**base, eval_episodes=3, eval_num_envs=2), tmp_path / "c", quiet=True)
    three.train()
    for row in rows(tmp_path / "c"):
        for key in (*keys, "policy_return", "plan_ms_median"):
            assert np.isfinite(float(row[key])), key
    assert json.loads((tmp_path / "c" / "config.json").read_text())["eval_num_envs"] == 2


def test_evaluations_over_vector_envs_with_a_one_state_planner_are_refused_before_the_run(
    tmp_path, monkeypatch
) -> None:
    from mbplan.planners import PLANNERS, Planner, RandomShooting
    from mbplan.types import PlanResult

    class OneAtATime(RandomShooting):
        """Random shooting's settings, with only a _plan: it plans one state at a time."""

        _search = Planner._search  # no search of its own to batch

        def _plan(self, objective, warm_start, horizon, rec):
            mean = self.initial_mean(warm_start, horizon)
            return PlanResult(actions=mean, cost=0.0, mean=mean, std=mean.clone())

    monkeypatch.setitem(PLANNERS, "one-at-a-time", OneAtATime)
    with pytest.raises(SettingError, match="eval_num_envs: planner one-at-a-time plans one state at a time"):
        ValueMPC(ValueMPCConfig(**SIM, planner="one-at-a-time", eval_num_envs=2), tmp_path / "a", quiet=True)
    assert not (tmp_path / "a" / "progress.csv").exists()
