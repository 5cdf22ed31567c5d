"""SAC: the update rule's pieces, seeding, checkpoints and resume."""

import json
import math

import numpy as np
import pytest
import torch

from mbplan.agents import SAC, SACConfig
from mbplan.agents.sac import SquashedGaussianActor
from mbplan.buffer import ReplayBuffer
from mbplan.cli import main

SMALL = dict(
    total_steps=300, learning_starts=100, batch_size=32, hidden=(32, 32), eval_every=150, eval_episodes=1
)


def test_squashed_log_prob_matches_the_change_of_variables():
    torch.manual_seed(0)
    actor = SquashedGaussianActor(3, 1, [16])
    obs = torch.randn(1, 3).expand(200_000, 3)
    a, logp = actor(obs, generator=torch.Generator().manual_seed(0))
    assert float(a.detach().abs().max()) < 1.0
    # the density integrates to one over (-1, 1): E_pi[1 / pi(a)] = 2 (the interval's length)
    assert float(torch.exp(-logp.detach().double()).mean()) == pytest.approx(2.0, rel=0.03)
    det, _ = actor(obs[:1], deterministic=True)
    h = actor.body(obs[:1])
    assert torch.allclose(det, torch.tanh(actor.mu(h)))


def test_updates_move_q_towards_the_bellman_target():
    cfg = SACConfig(hidden=(32, 32), batch_size=64, learning_rate=1e-3)
    from mbplan.agents import SACLearner

    learner = SACLearner(2, 1, cfg, seed=0)
    buf = ReplayBuffer(2, 1, seed=0)
    rng = np.random.default_rng(0)
    for _ in range(500):  # reward 1 everywhere, every transition terminal: Q* = 1
        buf.add(rng.normal(size=2), rng.uniform(-1, 1, 1), rng.normal(size=2), 1.0, terminated=True)
    losses = [learner.update(buf.sample(64))["critic_loss"] for _ in range(300)]
    assert losses[-1] < 0.05 * losses[0]
    batch = buf.sample(256)
    q1, q2 = learner.critic(torch.as_tensor(batch.obs), torch.as_tensor(batch.action))
    for q in (q1.detach(), q2.detach()):  # the 95th percentile: the max of 256 is one point's luck
        err = (q - 1).abs()
        assert float(err.mean()) < 0.05 and float(err.quantile(0.95)) < 0.15
    # the temperature falls towards the target entropy as the policy's entropy exceeds it
    assert learner.alpha < 1.0


def test_seeded_runs_repeat_and_write_their_files(tmp_path):
    a = SAC(SACConfig(**SMALL), tmp_path / "a", quiet=True).train()
    b = SAC(SACConfig(**SMALL), tmp_path / "b", quiet=True).train()
    assert a["eval_returns"] == b["eval_returns"] and a["eval_steps"] == [150, 300]
    for key in ("final_return", "env_steps", "wall_s", "s_per_env_step"):
        assert key in a
    assert (tmp_path / "a" / "learning_curve.png").exists()
    rows = (tmp_path / "a" / "progress.csv").read_text().splitlines()
    assert rows[0].startswith("env_steps,eval_return") and len(rows) == 3


def test_resume_equals_an_uninterrupted_run(tmp_path):
    whole = SAC(SACConfig(**SMALL), tmp_path / "whole", quiet=True).train()
    first = SAC(SACConfig(**{**SMALL, "total_steps": 150}), tmp_path / "split", quiet=True).train()
    assert first["env_steps"] == 150
    rest = SAC(SACConfig(**SMALL), tmp_path / "split", quiet=True).train(resume=True)
    assert rest["env_steps"] == 300
    assert rest["eval_returns"] == pytest.approx(whole["eval_returns"])
    with pytest.raises(ValueError, match="changed settings"):
        SAC(SACConfig(**{**SMALL, "seed": 5}), tmp_path / "split", quiet=True).train(resume=True)


def test_cli(tmp_path):
    out = tmp_path / "cli"
    main(["train", "sac", "--env", "Pendulum-v1", "--steps", "120", "--learning-starts", "100",
          "--eval-every", "120", "--eval-episodes", "1", "--out", str(out), "--quiet"])  # fmt: skip
    summary = json.loads((out / "summary.json").read_text())
    assert summary["env_steps"] == 120 and math.isfinite(summary["final_return"])
    with pytest.raises(SystemExit, match="Box"):
        main(
            ["train", "sac", "--env", "CartPole-v1", "--steps", "10", "--out", str(tmp_path / "x"), "--quiet"]
        )
