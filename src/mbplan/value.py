"""Learned values inside the sampling planners: a critic as the terminal cost, a policy's proposals.

Short-horizon MPC is greedy: it cannot see past ``x_H``. The lecture's answer is a
terminal cost ``V(x_H)``; where none is known, learn it. The pieces here turn an
actor-critic's networks into what :class:`~mbplan.mpc.MPC` takes, as TD-MPC, LOOP and
POLO do:

- :class:`CriticValue`: ``V(x) = Q(o, pi(o))`` from the critics, pessimistic over them
  (``mean - k std``; the minimum of two twins for ``k = 1``), as the terminal *cost*
  ``-V(x_H)``; used with the rollout's ``discount`` set to the critic's own ``gamma`` so
  that the planned objective is the critic's own ``H``-step bootstrap.
- :func:`policy_proposals`: the policy rolled through a one-step model, ``M`` candidate
  sequences the planner scores beside its own samples (:meth:`Planner.plan`'s
  ``proposals``), so a good policy's plan can win outright.

Both read observations: a model whose states are not the policy's observations (the
MuJoCo simulator's physics states) passes ``observe``
(:meth:`~mbplan.tasks.mujoco_tasks.MujocoTask.observation`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor, nn

Observe = Callable[[Tensor], Tensor]


class CriticValue:
    """A learned value ``V(x) = mean_i Q_i(o, a) - pessimism * std_i Q_i(o, a)``, ``a = pi(o)``.

    Called, it is the terminal *cost* ``-V(x)`` (costs are negated rewards).

    Args:
        critic: ``critic(obs (B, no), action (B, nu)) -> Q_1 (B,), ..., Q_K (B,)``
            (SAC's :class:`~mbplan.agents.sac.networks.TwinQ`).
        actor: ``actor(obs, deterministic=True) -> (action (B, nu), log_prob)``, actions
            in the critic's own units (SAC's ``[-1, 1]``).
        observe: the observation of a model state ``(B, nx) -> (B, no)``; identity when None.
        pessimism: ``k``; with two critics ``k = 1`` is their minimum (SAC's own target),
            ``k = 0`` their mean.
    """

    def __init__(
        self, critic: nn.Module, actor: nn.Module, *, observe: Observe | None = None, pessimism: float = 1.0
    ) -> None:
        if pessimism < 0:
            raise ValueError(f"pessimism must be >= 0, got {pessimism}")
        self.critic, self.actor, self.observe, self.pessimism = critic, actor, observe, float(pessimism)

    @classmethod
    def from_learner(cls, learner: Any, **kwargs: Any) -> CriticValue:
        """The value of a :class:`~mbplan.agents.sac.learners.SACLearner` (its live networks)."""
        return cls(learner.critic, learner.actor, **kwargs)

    @torch.no_grad()
    def value(self, state: Tensor) -> Tensor:
        """``V(x)`` ``(B,)`` of model states ``(B, nx)``, in the states' dtype."""
        obs = self.observe(state) if self.observe is not None else state
        param = next(self.critic.parameters())
        o = obs.to(device=param.device, dtype=param.dtype)
        a, _ = self.actor(o, deterministic=True)
        qs = torch.stack(list(self.critic(o, a)), dim=0)  # (K, B)
        v = qs.mean(dim=0)
        if self.pessimism and qs.shape[0] > 1:
            v = v - self.pessimism * qs.std(dim=0, unbiased=False)
        return v.to(device=state.device, dtype=state.dtype)

    def __call__(self, state: Tensor) -> Tensor:
        """The terminal cost ``-V(x)`` ``(B,)``."""
        return -self.value(state)


def policy_proposals(
    actor: nn.Module,
    step: Callable[[Tensor, Tensor], Tensor],
    *,
    num: int,
    low: Any,
    high: Any,
    observe: Observe | None = None,
    generator: torch.Generator | None = None,
) -> Callable[[Tensor, int], Tensor]:
    """``proposals(state, H) -> (M, H, nu)``: the policy rolled ``H`` steps through ``step``.

    The first of the ``M`` sequences follows the policy's mean action, the others sample
    it (different futures for a stochastic policy); actions are mapped from the actor's
    ``[-1, 1]`` to the bounds ``[low, high]`` the planner plans in.

    Args:
        actor: ``actor(obs, deterministic, generator) -> (action in [-1, 1], log_prob)``.
        step: the model, ``step(states (M, nx), actions (M, nu)) -> (M, nx)`` in the
            planner's action units (known dynamics, a learned model's mean, the simulator
            one step at a time: :func:`simulator_step`).
        num: ``M >= 1``.
        low, high: ``(nu,)`` the planner's action bounds.
        observe: the observation of a model state; identity when None.
        generator: the policy noise's generator (a fixed seed when None).
    """
    if int(num) < 1:
        raise ValueError(f"num must be at least 1, got {num}")
    lo = torch.as_tensor(low, dtype=torch.float64).reshape(-1)
    hi = torch.as_tensor(high, dtype=torch.float64).reshape(-1)
    device = next(actor.parameters()).device
    gen = generator if generator is not None else torch.Generator(device=device).manual_seed(0)

    @torch.no_grad()
    def propose(state: Tensor, horizon: int) -> Tensor:
        x = state.reshape(1, -1).expand(int(num), -1).clone()
        param = next(actor.parameters())
        seqs = []
        for _ in range(int(horizon)):
            obs = (observe(x) if observe is not None else x).to(device=param.device, dtype=param.dtype)
            sampled, _ = actor(obs, deterministic=False, generator=gen)
            mean, _ = actor(obs[:1], deterministic=True)
            a = torch.cat([mean, sampled[1:]], dim=0)
            u = lo.to(a) + (a + 1.0) * 0.5 * (hi - lo).to(a)
            seqs.append(u)
            x = step(x, u.to(device=x.device, dtype=x.dtype))
        return torch.stack(seqs, dim=1).to(state.device)

    return propose


def simulator_step(simulator: Any) -> Callable[[Tensor, Tensor], Tensor]:
    """One env step of a :class:`~mbplan.models.simulator.MujocoSimulator` from many physics
    states at once: ``step(states (M, nstate), actions (M, nu)) -> (M, nstate)``."""

    def step(states: Tensor, actions: Tensor) -> Tensor:
        out = simulator.rollout_numpy(states, actions.unsqueeze(1))  # (M, 1, nstate), reused buffer
        return torch.as_tensor(out[:, 0].copy(), dtype=states.dtype, device=states.device)

    return step
