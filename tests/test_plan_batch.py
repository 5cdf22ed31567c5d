"""``mbplan plan --num-envs B``: B envs of Gymnasium's vector API planned in one call per step."""

import csv
import json

import gymnasium as gym
import numpy as np
import pytest

from mbplan.cli import main
from mbplan.plan import PlanConfig, make_controller, play_plans
from mbplan.tasks import make_task

ARGS = ["plan", "--env", "Pendulum-v1", "--planner", "mppi", "--samples", "64", "--horizon", "8",
        "--max-steps", "25", "--no-compile", "--quiet"]  # fmt: skip


def _rows(folder):
    with (folder / "progress.csv").open(newline="") as f:
        return list(csv.DictReader(f))


def test_many_envs_play_every_episode_from_its_own_seed_in_order(tmp_path):
    out = tmp_path / "vec"
    assert main([*ARGS, "--episodes", "5", "--num-envs", "3", "--seed", "7", "--out", str(out)]) == 0
    rows = _rows(out)
    assert [int(r["episode"]) for r in rows] == [0, 1, 2, 3, 4] and all(r["steps"] == "25" for r in rows)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["num_envs"] == 3 and summary["env_steps"] == 125 and len(summary["episode_returns"]) == 5
    # episode i starts from the env's reset with seed 7 + i, whichever env plays it
    task = make_task("Pendulum-v1")
    config = PlanConfig(env="Pendulum-v1", planner="mppi", samples=32, horizon=5, episodes=4, max_steps=6,
                        compile=False, num_envs=3, seed=7)  # fmt: skip
    env = task.make_env(max_episode_steps=6)
    played = list(play_plans(make_controller(config, task, env)))
    assert [p.index for p in played] == [0, 1, 2, 3]
    for p in played:
        first, _ = gym.make("Pendulum-v1").reset(seed=7 + p.index)
        np.testing.assert_array_equal(p.episode.observations[0], first)
        assert len(p.episode.rewards) == 6 and p.episode.total == sum(p.episode.rewards)
        assert p.trace["plan_best_cost"].shape == (6,)


def test_async_envs_give_the_sync_envs_returns_and_one_env_is_the_unbatched_run(tmp_path):
    sync, asyn = tmp_path / "sync", tmp_path / "async"
    main([*ARGS, "--episodes", "3", "--num-envs", "2", "--out", str(sync)])
    main([*ARGS, "--episodes", "3", "--num-envs", "2", "--vector", "async", "--out", str(asyn)])
    returns = [json.loads((d / "summary.json").read_text())["episode_returns"] for d in (sync, asyn)]
    assert returns[0] == returns[1]
    one = tmp_path / "one"
    main([*ARGS, "--episodes", "1", "--num-envs", "1", "--out", str(one)])
    alone = json.loads((one / "summary.json").read_text())["episode_returns"][0]
    assert returns[0][0] == pytest.approx(alone, abs=1e-3)  # env 0 plans as the unbatched run, to rounding


@pytest.mark.parametrize(
    ("extra", "why"),
    [
        (["--replan-every", "2"], "every env replans every step"),
        (["--open-loop"], "every env replans every step"),
        (["--video"], "videos are filmed of one env"),
    ],
)
def test_what_many_envs_cannot_do_is_refused_in_one_line(tmp_path, capsys, extra, why):
    with pytest.raises(SystemExit) as stop:
        main([*ARGS, "--num-envs", "2", *extra, "--out", str(tmp_path / "x")])
    assert stop.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert (
        len(err) == 1 and why in err[0] and "many envs at once take planner cem, icem, mppi, random" in err[0]
    )
    assert not (tmp_path / "x").exists()


def test_the_simulator_model_plans_many_envs_from_their_physics_states(tmp_path, capsys):
    """``--model simulator --num-envs B``: each env's full physics state is read and all
    B x N sequences go through one ``mujoco.rollout`` call per planner iteration; env 0
    plays as the unbatched run (its planner's generator is the same, its rollouts too)."""
    sim_args = ["plan", "--env", "Hopper-v5", "--model", "simulator", "--planner", "cem", "--samples", "16",
                "--horizon", "5", "--iterations", "2", "--max-steps", "15", "--threads", "1",
                "--quiet"]  # fmt: skip
    vec, one = tmp_path / "vec", tmp_path / "one"
    assert main([*sim_args, "--episodes", "3", "--num-envs", "2", "--out", str(vec)]) == 0
    assert main([*sim_args, "--episodes", "1", "--out", str(one)]) == 0
    returns = json.loads((vec / "summary.json").read_text())["episode_returns"]
    alone = json.loads((one / "summary.json").read_text())["episode_returns"]
    assert len(returns) == 3 and returns[0] == pytest.approx(alone[0], abs=1e-6)
    with pytest.raises(SystemExit):
        main([*sim_args, "--num-envs", "2", "--vector", "async", "--out", str(tmp_path / "a")])
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "physics state" in err[0] and not (tmp_path / "a").exists()
