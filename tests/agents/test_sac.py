"""SAC: the update rule's pieces, seeding, checkpoints and resume."""

import dataclasses
import io
import json
import math

import gymnasium as gym
import numpy as np
import pytest
import torch

from mbplan.agents import SAC, SACConfig, SACLearner
from mbplan.agents.sac import LEARNERS, AutogradSACLearner, SquashedGaussianActor, make_learner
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


def _update_both(ours, ref, steps=10):
    """The same ``steps`` random batches (with terminations) through both learners."""
    rng = np.random.default_rng(0)
    for _ in range(steps):
        buf = ReplayBuffer(5, 2, seed=int(rng.integers(1000)))
        for _ in range(64):
            buf.add(rng.normal(size=5), rng.uniform(-1, 1, 2), rng.normal(size=5), rng.normal(),
                    terminated=bool(rng.random() < 0.2))  # fmt: skip
        batch = buf.sample(64)
        ours.update(batch)
        ref.update(batch)


def _assert_same_parameters(ours, ref, atol):
    assert ours.alpha == pytest.approx(ref.alpha, rel=1e-6)
    for net in ("actor", "critic", "critic_target"):
        for (name, p), q in zip(
            getattr(ours, net).named_parameters(), getattr(ref, net).parameters(), strict=True
        ):
            assert torch.allclose(p, q, atol=atol), (net, name, float((p - q).abs().max()))


@pytest.mark.parametrize("hidden", [(32, 32), (24, 16, 8)])
def test_hand_written_gradients_equal_autograds_update(hidden):
    cfg = SACConfig(hidden=hidden, learning_rate=1e-2, init_alpha=0.3, compile=False)
    ours, ref = SACLearner(5, 2, cfg, seed=3), AutogradSACLearner(5, 2, cfg, seed=3)
    with torch.no_grad():  # a log-std head that clamps on some rows, so the clamp's gradient is tested too
        for learner in (ours, ref):
            learner.actor.log_std.bias[0] = 2.5
    _update_both(ours, ref)
    _assert_same_parameters(ours, ref, atol=1e-5)
    # and the steps moved the weights: the test compares learning, not two idle copies
    fresh = SACLearner(5, 2, cfg, seed=3)
    assert not torch.allclose(ours.actor.mu.weight, fresh.actor.mu.weight, atol=1e-3)


def test_the_compiled_update_learns_as_the_eager_one():
    cfg = SACConfig(hidden=(32, 32), learning_rate=1e-2, init_alpha=0.3, compile=False)
    compiled = SACLearner(5, 2, dataclasses.replace(cfg, compile=True), seed=3)
    eager = SACLearner(5, 2, cfg, seed=3)
    assert compiled._update_fn is not compiled._update_pass and eager._update_fn == eager._update_pass
    compiled.warm_up(64)  # compiles; changes nothing, or the two would part below
    graphs = torch._dynamo.utils.counters["stats"]["unique_graphs"]
    _update_both(compiled, eager)
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] == graphs  # warm_up's graph served
    _assert_same_parameters(compiled, eager, atol=1e-5)


def test_loading_a_state_into_a_used_learner_continues_like_the_original():
    cfg = SACConfig(hidden=(16, 16), learning_rate=1e-2)
    buf = ReplayBuffer(3, 1, seed=0)
    rng = np.random.default_rng(1)
    for _ in range(200):
        buf.add(rng.normal(size=3), rng.uniform(-1, 1, 1), rng.normal(size=3), rng.normal())
    data = [buf.sample(32) for _ in range(8)]
    a, b = SACLearner(3, 1, cfg, seed=0), SACLearner(3, 1, cfg, seed=9)
    for batch in data[:4]:
        a.update(batch)
        b.update(batch)  # b's optimisers now hold state of their own
    saved = io.BytesIO()  # as a checkpoint does: a copy, not a's live tensors
    torch.save(a.state_dict(), saved)
    saved.seek(0)
    b.load_state_dict(torch.load(saved, weights_only=False))
    for batch in data[4:]:
        a.update(batch)
        b.update(batch)
    for p, q in zip(a.critic.parameters(), b.critic.parameters(), strict=True):
        assert torch.allclose(p, q, atol=1e-6), float((p - q).abs().max())
    assert a.alpha == pytest.approx(b.alpha, rel=1e-6)
    steps = [float(v["step"]) for opt in ("actor_opt", "critic_opt", "alpha_opt")
             for v in b.state_dict()[opt]["state"].values()]  # fmt: skip
    assert steps == [8.0] * len(steps)  # each parameter's Adam counter, once per update


def test_fused_adam_step_refuses_what_it_cannot_run():
    from mbplan.agents.sac import FusedAdamStep

    p = torch.nn.Parameter(torch.zeros(3))
    with pytest.raises(ValueError, match="Adam"):
        FusedAdamStep(torch.optim.SGD([p], lr=0.1))
    with pytest.raises(ValueError, match="settings"):
        FusedAdamStep(torch.optim.Adam([p], lr=0.1, fused=True), torch.optim.Adam([p], lr=0.2, fused=True))


@pytest.mark.parametrize("decay, betas", [(0.0, (0.9, 0.999)), (1e-2, (0.0, 0.99))])
def test_the_compiled_adam_arithmetic_steps_as_the_fused_kernel(decay, betas):
    from mbplan.agents.sac import FusedAdamStep

    gen = torch.Generator().manual_seed(0)
    init = [torch.randn(7, 5, generator=gen), torch.randn(3, generator=gen)]
    grads = [[torch.randn(t.shape, generator=gen) * 10.0**-k for t in init] for k in range(6)]
    stepped = []
    for compiled in (False, True):
        params = [torch.nn.Parameter(t.clone()) for t in init]
        opts = [torch.optim.Adam([p], lr=1e-2, betas=betas, weight_decay=decay, fused=True) for p in params]
        FusedAdamStep(opts[0]).apply(grads[0][:1])  # a counter ahead of the other: not shared
        adam = FusedAdamStep(*opts)
        assert adam.lists()[3][0] is not adam.lists()[3][1]
        step = torch.compile(adam.apply) if compiled else adam.apply
        with torch.no_grad():
            for g in grads[1:]:
                step(g)
        stepped.append(params)
    for p, q in zip(*stepped, strict=True):
        assert torch.allclose(p, q, rtol=0, atol=1e-6), float((p - q).abs().max())
    assert not torch.allclose(stepped[1][0], init[0], atol=1e-3)  # it moved


def test_adam_steps_without_flushes_are_adam_steps_to_the_bit():
    # flush_every=None: torch's Adam.step, moments in the subnormal range included; params=:
    # the others keep no state and do not move, as Adam.step leaves a parameter with no grad
    from mbplan.fused_adam import FusedAdamStep

    gen = torch.Generator().manual_seed(3)
    init = [torch.randn(6, 4, generator=gen), torch.randn(4, generator=gen), torch.randn(2, generator=gen)]
    mine = [torch.nn.Parameter(t.clone()) for t in init]
    ref = [torch.nn.Parameter(t.clone()) for t in init]
    opt = torch.optim.Adam(mine, lr=1e-3, fused=True)  # (weight decay: tests/models/test_training.py)
    ref_opt = torch.optim.Adam(ref, lr=1e-3, fused=True)
    adam = FusedAdamStep(opt, flush_every=None, params=mine[:2])
    grads = [[torch.randn(t.shape, generator=gen) for t in init[:2]] for _ in range(3)]
    grads += [[torch.zeros(6, 4), torch.zeros(4)]] * 900  # moments decaying into subnormals
    with torch.no_grad():
        for g in grads:
            adam.apply(g)
            for p, gp in zip(ref[:2], g, strict=True):
                p.grad = gp
            ref_opt.step()
    for p, q in zip(mine, ref, strict=True):
        assert torch.equal(p, q)
    assert mine[2] not in opt.state and torch.equal(mine[2], init[2])
    for p, q in zip(mine[:2], ref[:2], strict=True):
        for key in ("exp_avg", "exp_avg_sq", "step"):
            assert torch.equal(opt.state[p][key], ref_opt.state[q][key]), key
    m = opt.state[mine[0]]["exp_avg"]
    assert int(((m != 0) & (m.abs() < torch.finfo(m.dtype).tiny)).sum()) > 0  # they are there


def test_the_actors_action_alone_is_forwards_action():
    # SquashedGaussianActor.act: forward's actions to the bit, and the same draws taken
    from mbplan.agents.sac import SquashedGaussianActor

    actor = SquashedGaussianActor(3, 2, [16, 16], torch.Generator().manual_seed(0))
    obs = torch.randn(5, 3, generator=torch.Generator().manual_seed(1)) * 3
    for deterministic in (True, False):
        g1, g2 = (torch.Generator().manual_seed(7) for _ in range(2))
        with torch.no_grad():
            want, _ = actor(obs, deterministic=deterministic, generator=g1)
            got = actor.act(obs, deterministic=deterministic, generator=g2)
        assert torch.equal(got, want)
        assert torch.equal(g1.get_state(), g2.get_state())
        assert deterministic or not torch.equal(got, actor.act(obs, generator=g2))  # it draws


@pytest.mark.parametrize("compiled", [False, True])
def test_adam_moments_do_not_linger_below_the_normal_range(compiled):
    # Gradients that fall to zero and stay there: torch's Adam leaves the first moment
    # decaying through the subnormal range (slow arithmetic on x86); FusedAdamStep sets
    # it to zero there (at step 896, a flush step of the eager path), at no cost in the steps.
    from mbplan.agents.sac import FusedAdamStep

    p, ref = torch.nn.Parameter(torch.ones(4)), torch.nn.Parameter(torch.ones(4))
    adam = FusedAdamStep(torch.optim.Adam([p], lr=1e-3, fused=True))
    ref_opt = torch.optim.Adam([ref], lr=1e-3, fused=True)  # torch's own call of the same kernel
    adam.lists()  # the state, made before compiling (as SACLearner.update does)
    step = torch.compile(adam.apply) if compiled else adam.apply
    grads = [torch.tensor([1.0, 1e-3, 0.0, 1.0])] + [torch.tensor([0.0, 0.0, 0.0, 1.0])] * 895
    with torch.no_grad():
        for g in grads:
            step([g])
            ref.grad = g
            ref_opt.step()

    def subnormal(t):
        return int(((t != 0) & (t.abs() < torch.finfo(t.dtype).tiny)).sum())

    assert subnormal(ref_opt.state[ref]["exp_avg"]) == 2  # the case arises
    _, (m,), (v,), _ = adam.lists()
    assert subnormal(m) == 0 and subnormal(v) == 0
    # eagerly the same numbers; compiled, float32 rounding over 896 steps
    assert torch.allclose(p, ref, rtol=0, atol=0 if not compiled else 1e-5)


def test_updates_move_q_towards_the_bellman_target():
    cfg = SACConfig(hidden=(32, 32), batch_size=64, learning_rate=1e-3)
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
    # progress.csv keeps the first part's rows and continues after them
    rows = [ln.split(",")[0] for ln in (tmp_path / "split" / "progress.csv").read_text().splitlines()]
    assert rows == ["env_steps", "150", "300"]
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


def test_bfloat16_products_give_nearly_the_float32_gradients():
    # One pass of each loss at a 64-wide hidden layer: bfloat16 keeps 8 bits, so each
    # gradient is within a few percent of float32's (a wrong transpose or a missing
    # float32 accumulation would be far off), and the float32 layers are nearly exact.
    cfg = SACConfig(hidden=(64, 64))
    exact, low = (
        SACLearner(5, 2, cfg, seed=3),
        SACLearner(5, 2, dataclasses.replace(cfg, bfloat16=True), seed=3),
    )
    rng = np.random.default_rng(0)
    obs, nxt = (torch.as_tensor(rng.normal(size=(128, 5)), dtype=torch.float32) for _ in range(2))
    act = torch.as_tensor(rng.uniform(-1, 1, (128, 2)), dtype=torch.float32)
    rew, done = torch.as_tensor(rng.normal(size=128), dtype=torch.float32), torch.zeros(128)
    eps = torch.as_tensor(rng.normal(size=(256, 2)), dtype=torch.float32)
    with torch.no_grad():
        out = {}
        for name, learner in (("exact", exact), ("low", low)):
            grads, loss, hs, sq, alpha = learner._critic_pass(obs, act, rew, nxt, done, eps)
            actor_grads, _ = learner._actor_pass(obs, hs, sq, alpha)
            out[name] = (grads + actor_grads, float(loss))
    assert out["low"][1] == pytest.approx(out["exact"][1], rel=1e-2)
    names = [n for n, _ in exact.critic.named_parameters()] + [n for n, _ in exact.actor.named_parameters()]
    for name, g, h in zip(names, out["exact"][0], out["low"][0], strict=True):
        rel = float((g - h).norm() / g.norm())
        assert rel < 0.05, (name, rel)  # measured 0.1-3% (the actor's, through the critics)
    assert any(
        float((g - h).abs().max()) > 0 for g, h in zip(out["exact"][0], out["low"][0], strict=True)
    )  # it rounded


class _Opaque(gym.Env):
    """An env whose state mbplan cannot read: obs = (t / 10, noise)."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._t = 0
        return np.array([0.0, self.np_random.normal()], np.float32), {}

    def step(self, action):
        self._t += 1
        obs = np.array([self._t / 10, self.np_random.normal()], np.float32)
        return obs, -float(np.square(action).sum()), False, False, {}


def test_resuming_on_an_env_whose_state_cannot_be_restored_never_makes_up_a_transition(tmp_path, capsys):
    from mbplan import Task

    task = Task.from_functions(_Opaque, lambda s, a, n: (a**2).sum(dim=1), env_id="tests/Opaque-v0")
    cfg = dict(env=task.env_id, learning_starts=20, eval_every=40, eval_episodes=1, batch_size=8,
               hidden=(8, 8), max_steps=30)  # fmt: skip
    SAC(
        SACConfig(total_steps=40, **cfg), tmp_path / "run", quiet=True, task=task
    ).train()  # stops mid-episode
    agent = SAC(SACConfig(total_steps=80, **cfg), tmp_path / "run", quiet=True, task=task)
    agent.train(resume=True)
    assert "cannot be restored" in capsys.readouterr().err
    data = agent.buffer.get()
    assert len(data.obs) == 80
    # every stored transition is one the env made: t advances by one step within an episode
    np.testing.assert_allclose(data.next_obs[:, 0], data.obs[:, 0] + 0.1, atol=1e-6)
    assert data.obs[40, 0] == 0.0  # the resumed run started a new episode


def test_the_public_api_fallbacks_step_as_the_private_kernels(monkeypatch):
    # where a torch build lacks torch._fused_adam_ or aten.threshold_backward, the same
    # update runs on public tensor operations, to float rounding
    import mbplan.agents.sac.gradients as gradients
    import mbplan.fused_adam as fused_adam

    cfg = SACConfig(hidden=(32, 32), learning_rate=1e-2)
    fast, slow = SACLearner(5, 2, cfg, seed=1), SACLearner(5, 2, cfg, seed=1)
    called = []
    monkeypatch.setattr(fused_adam, "_FUSED_ADAM", None)
    monkeypatch.setattr(gradients, "_threshold_backward", None)
    monkeypatch.setattr(torch, "where", lambda *a, **k: called.append(1) or _where(*a, **k))
    _update_both(slow, _Idle(), steps=10)
    monkeypatch.undo()
    assert called  # the fallback ran
    _update_both(fast, _Idle(), steps=10)
    _assert_same_parameters(fast, slow, atol=1e-5)
    fresh = SACLearner(5, 2, cfg, seed=1)
    assert not torch.allclose(fast.actor.mu.weight, fresh.actor.mu.weight, atol=1e-3)


_where = torch.where


class _Idle:
    def update(self, batch):
        pass


def test_the_autograd_learner_is_selectable_and_the_global_rng_untouched(tmp_path):
    before = torch.get_rng_state()
    learner = make_learner(5, 2, SACConfig(hidden=(16,), gradients="autograd"), seed=0)
    assert type(learner) is AutogradSACLearner
    assert type(make_learner(5, 2, SACConfig(hidden=(16,)), seed=0)) is SACLearner
    assert torch.equal(torch.get_rng_state(), before)  # initialisation draws from its own generator
    cfg = SACConfig(env="Pendulum-v1", total_steps=60, learning_starts=20, batch_size=16, hidden=(16,),
                    eval_every=60, eval_episodes=1, max_steps=30)  # fmt: skip
    runs = {}
    for gradients in ("manual", "autograd"):
        agent = SAC(dataclasses.replace(cfg, gradients=gradients), tmp_path / gradients, quiet=True)
        assert isinstance(agent.learner, LEARNERS[gradients])
        runs[gradients] = agent.train()
    # the same run to float rounding: the same actions, the same returns
    assert runs["manual"]["final_return"] == pytest.approx(runs["autograd"]["final_return"], rel=1e-4)
