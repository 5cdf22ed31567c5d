"""SAC's update rule, twice: hand-written gradients (fast) and autograd (the reference).

Per gradient step, in this order: the temperature loss ``-log(alpha) (log pi +
H_target)``, the critics' loss ``1/2 sum_i (Q_i(s, a) - y)^2`` with ``y = r + gamma (1 -
done) (min_i Q'_i(s', a') - alpha log pi(a'|s'))``, the actor's loss ``alpha log pi(a|s)
- min_i Q_i(s, a)``, then ``Q' <- tau Q + (1 - tau) Q'``. Actions live in ``[-1, 1]``.

:class:`SACLearner` writes the gradients out (:mod:`~mbplan.agents.sac.gradients`) and
steps Adam through torch's fused kernel (:class:`~mbplan.fused_adam.FusedAdamStep`);
the whole update is one function of tensors (critics' pass and step, actor's pass and
its and the temperature's step, the Polyak average), so ``compile`` hands it to
``torch.compile`` as one graph and ``bfloat16`` runs its hidden-to-hidden products in
bfloat16. The temperature's Adam step is taken with the actor's; its new value is first
used by the next update either way. :class:`AutogradSACLearner` is the same losses in
the same order by autograd and ``torch.optim``: slower, otherwise interchangeable (the
same parameters, optimisers and checkpoints). ``SACConfig.gradients`` picks one
(:func:`make_learner`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from mbplan.agents.sac.config import SACConfig
from mbplan.agents.sac.gradients import actor_grads, twin_q_grads, twin_q_input_grad
from mbplan.agents.sac.networks import Squashed, SquashedGaussianActor, TwinQ
from mbplan.buffer import TransitionBatch
from mbplan.fused_adam import FusedAdamStep
from mbplan.speed import Compiled


class SACLearner:
    """The SAC update rule with hand-written gradients (see the module docstring).

    Args:
        obs_dim: observation size.
        act_dim: action size.
        config: learning rate, discount, Polyak ``tau``, sizes, temperature settings.
        seed: seeds the networks' initial weights (a generator of their own, on the CPU)
            and the policy noise (another, on the device); the global RNG is not touched.
    """

    def __init__(self, obs_dim: int, act_dim: int, config: SACConfig, seed: int) -> None:
        self.device = torch.device(config.device)
        hidden = list(config.hidden)
        init = torch.Generator().manual_seed(seed)  # the stream torch.manual_seed(seed) gave
        self.actor = SquashedGaussianActor(obs_dim, act_dim, hidden, init).to(self.device)
        self.critic = TwinQ(obs_dim, act_dim, hidden, init).to(self.device)
        self.critic_target = TwinQ(obs_dim, act_dim, hidden, init).to(self.device)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        self.log_alpha = torch.tensor(math.log(config.init_alpha), device=self.device, requires_grad=True)
        self.target_entropy = float(-act_dim if config.target_entropy is None else config.target_entropy)
        lr = config.learning_rate
        # fused: one kernel per step for all of a network's tensors (CPU and CUDA)
        # instead of a dozen small ops per tensor; the same Adam arithmetic
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=lr, fused=True)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=lr, fused=True)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=lr, fused=True)
        # the temperature's step can wait for the actor's: its new value is first used next update
        self._critic_step = FusedAdamStep(self.critic_opt)
        self._actor_alpha_step = FusedAdamStep(self.actor_opt, self.alpha_opt)
        self.gamma, self.tau = config.gamma, config.tau
        speed = config.speed()  # as given, or auto settled for this machine (mbplan.speed)
        self.bfloat16 = speed["bfloat16"].value
        self._params: list[Tensor] = list(self.critic.parameters())
        # under compile, the whole update below (both passes, both Adam steps and the
        # Polyak average) is one graph, so the compiler fuses each parameter's Adam and
        # Polyak arithmetic with the kernels that made its gradient
        self._update_fn = (
            Compiled(self._update_pass, "the SAC update") if speed["compile"].value else self._update_pass
        )
        self._target_params: list[Tensor] = list(self.critic_target.parameters())
        self.generator = torch.Generator(device=self.device).manual_seed(seed + 1)
        self.updates = 0

    @property
    def alpha(self) -> float:
        """The current entropy temperature."""
        return float(self.log_alpha.detach().exp())

    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        """``(nu,)`` action in ``[-1, 1]`` for one observation."""
        with torch.no_grad():
            o = torch.as_tensor(obs, dtype=torch.float32, device=self.device).unsqueeze(0)
            a = self.actor.act(o, deterministic=deterministic, generator=self.generator)
        return a[0].cpu().numpy()

    @torch.no_grad()
    def update(self, batch: TransitionBatch) -> dict[str, float]:
        """One gradient step on each loss; actions in the batch are in ``[-1, 1]``.

        The gradients are written out (chain rule through the layers kept from the
        forward passes) rather than left to autograd: the same numbers without
        autograd's graph and bookkeeping, which at these sizes cost about as much as
        the products (``tests/agents/test_sac.py`` checks every parameter against
        :class:`AutogradSACLearner`). The policy runs once on ``s`` and ``s'`` together.
        """
        dev = self.device
        obs = torch.as_tensor(batch.obs, device=dev)
        act = torch.as_tensor(batch.action, device=dev)
        rew = torch.as_tensor(batch.reward, device=dev)
        nxt = torch.as_tensor(batch.next_obs, device=dev)
        done = torch.as_tensor(batch.terminated, device=dev, dtype=torch.float32)  # timeouts bootstrap
        n, nu = act.shape
        g = self.generator
        eps = torch.cat(
            [torch.randn((n, nu), generator=g, device=dev), torch.randn((n, nu), generator=g, device=dev)]
        )
        for adam in (self._critic_step, self._actor_alpha_step):
            adam.lists()  # the Adam state is made (once) outside the compiled graph
        critic_loss, actor_loss, alpha, entropy = self._update_fn(obs, act, rew, nxt, done, eps).tolist()
        self.updates += 1
        return dict(critic_loss=critic_loss, actor_loss=actor_loss, alpha=alpha, entropy=entropy)

    @torch.no_grad()
    def warm_up(self, batch_size: int) -> None:
        """Run the update once on a zero batch of ``batch_size`` rows and undo it, which
        compiles it under ``compile`` (ahead of the first update, so it is not timed with
        it): every parameter, moment, step counter and the generator are as before."""
        dev, obs_dim, nu = self.device, self.actor.body_layers()[0].in_features, self.actor.mu.out_features
        # distinct tensors: the compiled graph is specialised on which inputs alias
        obs, nxt = (torch.zeros(batch_size, obs_dim, device=dev) for _ in range(2))
        rew, done = (torch.zeros(batch_size, device=dev) for _ in range(2))
        act, eps = torch.zeros(batch_size, nu, device=dev), torch.zeros(2 * batch_size, nu, device=dev)
        adams = (self._critic_step, self._actor_alpha_step)
        lists = [ts for adam in adams for ts in adam.lists()]
        state = {id(t): t for ts in [*lists, self._target_params] for t in ts}  # steps are shared
        saved, taken = {k: t.clone() for k, t in state.items()}, [adam._taken for adam in adams]
        self._update_fn(obs, act, rew, nxt, done, eps)
        for k, t in state.items():
            t.copy_(saved[k])
        for adam, n in zip(adams, taken, strict=True):
            adam._taken = n

    def _update_pass(
        self, obs: Tensor, act: Tensor, rew: Tensor, nxt: Tensor, done: Tensor, eps: Tensor
    ) -> Tensor:
        """One update on tensors (see :meth:`update`; ``eps`` ``(2B, nu)`` the policy's
        noise on ``s`` and ``s'``): critics' pass and Adam step, actor's pass and its and
        the temperature's Adam step, Polyak average. Returns ``(4,)``: the critics' and
        the actor's loss, ``alpha`` (before its step) and the policy's entropy estimate."""
        n = obs.shape[0]
        critic_grads, critic_loss, hs, sq, alpha = self._critic_pass(obs, act, rew, nxt, done, eps)
        log_pi = sq.log_prob[:n]
        self._critic_step.apply(critic_grads)
        actor_grads, actor_loss = self._actor_pass(obs, hs, sq, alpha)
        # temperature: d/dlog(alpha) of -log(alpha) (log pi + H_target), batch mean
        self._actor_alpha_step.apply([*actor_grads, -(log_pi.mean() + self.target_entropy)])
        torch._foreach_lerp_(self._target_params, self._params, self.tau)  # Q' <- Q' + tau (Q - Q')
        return torch.stack([critic_loss, actor_loss, alpha, -log_pi.mean()])

    def _critic_pass(
        self, obs: Tensor, act: Tensor, rew: Tensor, nxt: Tensor, done: Tensor, eps: Tensor
    ) -> tuple[list[Tensor], Tensor, list[Tensor], Squashed, Tensor]:
        """The policy on ``s`` and ``s'`` (rows ``2B``, noise ``eps``), the TD target and
        the critics' gradients (``parameters()`` order) and loss; the policy's layers,
        its squashed sample and ``alpha`` for :meth:`_actor_pass`. No state changes."""
        n = obs.shape[0]
        low = self.bfloat16
        hs, sq = self.actor.forward_layers(torch.cat([obs, nxt]), eps, low)
        alpha = self.log_alpha.exp()
        # critics: dL/dQ_i = (Q_i - y) / B for L = 1/2 sum_i mean (Q_i - y)^2
        q_t, _ = self.critic_target.forward_layers(torch.cat([nxt, sq.action[n:]], dim=-1), low)
        y = rew + self.gamma * (1 - done) * (torch.min(q_t[0], q_t[1]) - alpha * sq.log_prob[n:])
        q, inputs = self.critic.forward_layers(torch.cat([obs, act], dim=-1), low)
        diff = q - y
        critic_loss = 0.5 * (diff * diff).mean(1).sum()
        return twin_q_grads(self.critic, inputs, diff / n, low), critic_loss, hs, sq, alpha

    def _actor_pass(
        self, obs: Tensor, hs: list[Tensor], sq: Squashed, alpha: Tensor
    ) -> tuple[list[Tensor], Tensor]:
        """The actor's gradients (``parameters()`` order) and loss ``mean(alpha log pi -
        min_i Q_i(s, pi))``, through the critics as they are now (after their step)."""
        n = obs.shape[0]
        low = self.bfloat16
        q_pi, inputs = self.critic.forward_layers(torch.cat([obs, sq.action[:n]], dim=-1), low)
        first = q_pi[0] <= q_pi[1]  # the min's gradient goes to the smaller twin
        actor_loss = (alpha * sq.log_prob[:n] - torch.where(first, q_pi[0], q_pi[1])).mean()
        dq = torch.stack([first, ~first]).to(q_pi.dtype).mul_(-1.0 / n)
        d_action = twin_q_input_grad(self.critic, inputs, dq, start=obs.shape[1], low=low)
        return actor_grads(self.actor, hs, sq, n, d_action, alpha / n, low), actor_loss

    def state_dict(self) -> dict[str, Any]:
        """Networks, optimisers, temperature, generator, counter."""
        return dict(
            actor=self.actor.state_dict(),
            critic=self.critic.state_dict(),
            critic_target=self.critic_target.state_dict(),
            log_alpha=self.log_alpha.detach().clone(),
            actor_opt=FusedAdamStep.state_dict(self.actor_opt),
            critic_opt=FusedAdamStep.state_dict(self.critic_opt),
            alpha_opt=FusedAdamStep.state_dict(self.alpha_opt),
            generator=self.generator.get_state(),
            updates=self.updates,
        )

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`."""
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.critic_target.load_state_dict(state["critic_target"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.alpha_opt.load_state_dict(state["alpha_opt"])
        self._critic_step.reset()
        self._actor_alpha_step.reset()
        self.generator.set_state(state["generator"])
        self.updates = int(state["updates"])


class AutogradSACLearner(SACLearner):
    """:class:`SACLearner` with autograd's gradients: the same losses, in the same order.

    The reference the hand-written gradients are tested and timed against
    (``tests/agents/test_sac.py``, ``benchmarks/sac_update.py``); slower, otherwise
    interchangeable (the same parameters, optimisers and checkpoints).
    """

    def update(self, batch: TransitionBatch) -> dict[str, float]:
        """One gradient step on each loss, by autograd."""
        dev = self.device
        obs, act, rew, nxt = (
            torch.as_tensor(x, device=dev) for x in (batch.obs, batch.action, batch.reward, batch.next_obs)
        )
        done = torch.as_tensor(batch.terminated, device=dev, dtype=torch.float32)
        pi, log_pi = self.actor(obs, generator=self.generator)
        alpha = self.log_alpha.detach().exp()
        self.alpha_opt.zero_grad()
        (-(self.log_alpha * (log_pi.detach() + self.target_entropy)).mean()).backward()
        self.alpha_opt.step()
        with torch.no_grad():
            a2, log_p2 = self.actor(nxt, generator=self.generator)
            y = rew + self.gamma * (1 - done) * (torch.min(*self.critic_target(nxt, a2)) - alpha * log_p2)
        q1, q2 = self.critic(obs, act)
        critic_loss = 0.5 * (F.mse_loss(q1, y) + F.mse_loss(q2, y))
        self.critic_opt.zero_grad()
        critic_loss.backward()
        self.critic_opt.step()
        self.critic.requires_grad_(False)  # only dQ/da is needed here
        actor_loss = (alpha * log_pi - torch.min(*self.critic(obs, pi))).mean()
        self.actor_opt.zero_grad()
        actor_loss.backward()
        self.actor_opt.step()
        self.critic.requires_grad_(True)
        with torch.no_grad():
            torch._foreach_lerp_(self._target_params, self._params, self.tau)
        self.updates += 1
        return dict(
            critic_loss=critic_loss.item(),
            actor_loss=actor_loss.item(),
            alpha=alpha.item(),
            entropy=-log_pi.detach().mean().item(),
        )


#: The learners by ``SACConfig.gradients``.
LEARNERS: dict[str, type[SACLearner]] = {"manual": SACLearner, "autograd": AutogradSACLearner}


def make_learner(obs_dim: int, act_dim: int, config: SACConfig, seed: int) -> SACLearner:
    """The learner ``config.gradients`` names (see :data:`LEARNERS`)."""
    return LEARNERS[config.gradients](obs_dim, act_dim, config, seed)
