"""Learned values inside the sampling planners: a critic as the terminal cost, a policy's proposals.

Short-horizon MPC is greedy: it cannot see past ``x_H``. The lecture's answer is a
terminal cost ``V(x_H)``; where none is known, learn it. The pieces here turn an
actor-critic's networks into what :class:`~mbplan.mpc.MPC` takes, as TD-MPC, LOOP and
POLO do:

- :class:`CriticValue`: ``V(x) = Q(o, pi(o))`` from the critics, pessimistic over them
  (``mean - k std``; the minimum of two twins for ``k = 1``), as the terminal *cost*
  ``-V(x_H)``; used with the rollout's ``discount`` set to the critic's own ``gamma`` so
  that the planned objective is the critic's own ``H``-step bootstrap.
- :class:`ValueEnsemble` and :class:`TDValue`: a state value ``V(o)`` learned by ``n``-step TD
  on the transitions the controller itself collected (no policy inside it, so no
  actions the data never took: POLO's value, fitted as a critic is), pessimistic over
  its members (``mean - k std``), and the same terminal cost.
- :func:`policy_proposals`: the policy rolled through a one-step model, ``M`` candidate
  sequences the planner scores beside its own samples (:meth:`Planner.plan`'s
  ``proposals``), so a good policy's plan can win outright.

Both read observations: a model whose states are not the policy's observations (the
MuJoCo simulator's physics states) passes ``observe``
(:meth:`~mbplan.tasks.mujoco_tasks.MujocoTask.observation`).
"""

from __future__ import annotations

import abc
import copy
import math
from collections.abc import Callable
from typing import Any, Self

import numpy as np
import torch
from torch import Tensor, nn

from mbplan.buffer import ReplayBuffer
from mbplan.types import state_generators

Observe = Callable[[Tensor], Tensor]


def pessimistic(values: Tensor, k: float) -> Tensor:
    """``mean - k std`` over the members ``(K, B) -> (B,)`` (the population std; one member: its value)."""
    v = values.mean(dim=0)
    if k and values.shape[0] > 1:
        v = v - k * values.std(dim=0, unbiased=False)
    return v


class _LearnedValue(abc.ABC):
    """What every learned value shares: the terminal cost it gives and its optimistic view."""

    pessimism: float

    @abc.abstractmethod
    def value(self, state: Tensor) -> Tensor:
        """``V(x)`` ``(B,)`` of model states ``(B, nx)``, in the states' dtype."""

    def __call__(self, state: Tensor) -> Tensor:
        """The terminal cost ``-V(x)`` ``(B,)``."""
        return -self.value(state)

    def optimistic(self, optimism: float) -> Self:
        """A view of the same networks valued ``mean + optimism * std`` over the members.

        For exploring, as POLO does with its value ensemble: a planner guided by it seeks
        the states the members disagree about, those the data has not settled. The
        members are shared, so the view follows their training.

        Args:
            optimism: ``c >= 0`` (0: the members' mean).
        """
        if not math.isfinite(optimism) or optimism < 0:
            raise ValueError(f"optimism must be a finite number >= 0, got {optimism}")
        view = copy.copy(self)
        view.pessimism = -float(optimism)
        return view


class CriticValue(_LearnedValue):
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
        return pessimistic(qs, self.pessimism).to(device=state.device, dtype=state.dtype)


class ValueEnsemble(nn.Module):
    """``K`` independent ReLU MLPs ``V_k(o)``, held as batched weights and evaluated at once.

    Args:
        obs_dim: ``no``.
        members: ``K >= 1``.
        hidden: width of each hidden layer.
        depth: hidden layers per member (``>= 1``).
        generator: the initialisation's generator (``nn.Linear``'s scheme per member).
    """

    def __init__(
        self, obs_dim: int, members: int = 5, hidden: int = 256, depth: int = 2,
        generator: torch.Generator | None = None,
    ) -> None:  # fmt: skip
        super().__init__()
        if obs_dim < 1 or members < 1 or hidden < 1 or depth < 1:
            raise ValueError(
                f"need obs_dim, members, hidden, depth >= 1; got {obs_dim}, {members}, {hidden}, {depth}"
            )
        sizes = [int(obs_dim), *([int(hidden)] * int(depth)), 1]
        self.members = int(members)
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for d_in, d_out in zip(sizes[:-1], sizes[1:], strict=True):
            bound = 1.0 / math.sqrt(d_in)  # nn.Linear's: kaiming_uniform(a=sqrt 5) and its bias
            w = torch.empty(self.members, d_in, d_out).uniform_(-bound, bound, generator=generator)
            b = torch.empty(self.members, 1, d_out).uniform_(-bound, bound, generator=generator)
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(b))

    def forward(self, obs: Tensor) -> Tensor:
        """``(K, B)`` values of observations ``(B, no)`` (every member on the same rows) or
        ``(K, B, no)`` (member ``k`` on its own rows ``obs[k]``)."""
        x = obs.unsqueeze(0).expand(self.members, -1, -1) if obs.ndim == 2 else obs
        n = len(self.weights)
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            x = torch.baddbmm(b, x, w)
            if i < n - 1:
                x = torch.relu(x)
        return x.squeeze(-1)


class TDValue(_LearnedValue):
    """A state value fitted by ``n``-step TD on replayed transitions, and the terminal cost it gives.

    Each member ``k`` regresses ``V_k(o_t)`` on ``sum_{j<m} gamma^j r_{t+j} + gamma^m
    Vbar_k(o_{t+m})`` over its own minibatch (``m <= n`` steps within the episode;
    :meth:`ReplayBuffer.n_step`), ``Vbar_k`` a Polyak average of ``V_k``; a truncated
    episode bootstraps, a terminated one does not. The value is the behaviour's, the controller
    that collected the data, so it holds no action the data never took; the planner is
    kept from the states where the members disagree by
    ``V(o) = mean_k V_k(o) - pessimism * std_k V_k(o)``.

    Args:
        obs_dim: ``no``.
        gamma: the discount (the rollout's ``discount``).
        members: ``K``.
        hidden: width of each member's hidden layers.
        depth: hidden layers per member.
        learning_rate: Adam's.
        tau: Polyak coefficient of the targets.
        pessimism: ``k >= 0``.
        observe: the observation of a model state ``(B, nx) -> (B, no)``; identity when None.
        seed: seeds the initialisation.
        device: where the networks live.
    """

    def __init__(
        self,
        obs_dim: int,
        *,
        gamma: float,
        members: int = 5,
        hidden: int = 256,
        depth: int = 2,
        learning_rate: float = 3e-4,
        tau: float = 0.005,
        pessimism: float = 1.0,
        observe: Observe | None = None,
        seed: int = 0,
        device: str | torch.device = "cpu",
    ) -> None:
        if not 0.0 < gamma <= 1.0:
            raise ValueError(f"gamma must be in (0, 1], got {gamma}")
        if not 0.0 < tau <= 1.0:
            raise ValueError(f"tau must be in (0, 1], got {tau}")
        if pessimism < 0:
            raise ValueError(f"pessimism must be >= 0, got {pessimism}")
        gen = torch.Generator().manual_seed(int(seed))
        self.net = ValueEnsemble(obs_dim, members, hidden, depth, generator=gen).to(device)
        self.target = ValueEnsemble(obs_dim, members, hidden, depth).to(device)
        self.target.load_state_dict(self.net.state_dict())
        self.target.requires_grad_(False)
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=learning_rate)
        self.gamma, self.tau, self.pessimism = float(gamma), float(tau), float(pessimism)
        self.observe = observe
        self.device = torch.device(device)
        self.updates = 0

    @property
    def members(self) -> int:
        """``K``."""
        return self.net.members

    def update(
        self, obs: np.ndarray, reward: np.ndarray, next_obs: np.ndarray, discount: np.ndarray
    ) -> float:
        """One Adam step towards ``reward + discount * Vbar_k(next_obs)`` (a one-step
        transition has ``discount = gamma (1 - terminated)``; :meth:`ReplayBuffer.n_step`
        gives ``n``-step ones). The ``K * B`` rows are split among the members, member
        ``k`` taking rows ``k B .. (k + 1) B - 1``; returns the TD loss.

        Args:
            obs: ``(K B, no)``.
            reward: ``(K B,)``.
            next_obs: ``(K B, no)``.
            discount: ``(K B,)``.
        """
        k = self.members
        n = len(obs)
        if n < k or n % k:
            raise ValueError(f"a batch of {n} transitions cannot be split among {k} members")

        def rows(a: np.ndarray) -> Tensor:
            t = torch.as_tensor(a, dtype=torch.float32, device=self.device)
            return t.reshape(k, n // k, *t.shape[1:])

        with torch.no_grad():
            y = rows(reward) + rows(discount) * self.target(rows(next_obs))
        loss = (self.net(rows(obs)) - y).pow(2).mean()
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        with torch.no_grad():
            for p, q in zip(self.target.parameters(), self.net.parameters(), strict=True):
                p.lerp_(q, self.tau)
        self.updates += 1
        return float(loss.detach())

    def update_from(self, buffer: ReplayBuffer, batch_size: int, n: int = 1) -> float:
        """One update on ``batch_size`` ``n``-step transitions per member, drawn uniformly
        from ``buffer`` (its own generator)."""
        positions = buffer.rng.integers(0, len(buffer), size=batch_size * self.members)
        return self.update(*buffer.n_step(positions, n, self.gamma))

    @torch.no_grad()
    def members_value(self, obs: Tensor) -> Tensor:
        """``(K, B)``: each member's value of observations ``(B, no)``."""
        return self.net(obs.to(device=self.device, dtype=torch.float32))

    @torch.no_grad()
    def value(self, state: Tensor) -> Tensor:
        """``V(x)`` ``(B,)`` of model states ``(B, nx)``, in the states' dtype."""
        obs = self.observe(state) if self.observe is not None else state
        return pessimistic(self.members_value(obs), self.pessimism).to(device=state.device, dtype=state.dtype)

    def with_observe(self, observe: Observe | None) -> TDValue:
        """A view of the same networks reading model states through ``observe``."""
        view = copy.copy(self)
        view.observe = observe
        return view

    def state_dict(self) -> dict[str, Any]:
        """Networks, targets, optimiser and the update count."""
        return dict(
            net=self.net.state_dict(), target=self.target.state_dict(),
            optimizer=self.optimizer.state_dict(), updates=self.updates,
        )  # fmt: skip

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`state_dict` gave."""
        self.net.load_state_dict(state["net"])
        self.target.load_state_dict(state["target"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.updates = int(state["updates"])


class PolicyProposals:
    """``proposals(state, H)``: the policy rolled ``H`` steps through a one-step model
    (what :func:`policy_proposals` makes; see there).

    Called on one state ``(nx,)`` it returns ``(M, H, nu)``, drawing the policy's noise
    from :attr:`generator`; on a batch ``(B, nx)`` (:class:`~mbplan.mpc.BatchMPC`'s
    call) it returns ``(B, M, H, nu)``, state ``b`` drawing from its own generator
    (:meth:`state_generators`: :attr:`generator` for state 0, as the planners'), and the
    model stepping every state's ``M`` rows in one call. So a batch of one proposes what
    the one-state call proposes, and a state's noise never depends on the others.
    """

    def __init__(
        self,
        actor: nn.Module,
        step: Callable[[Tensor, Tensor], Tensor],
        num: int,
        low: Any,
        high: Any,
        observe: Observe | None,
        generator: torch.Generator,
    ) -> None:
        self.actor, self.step, self.num, self.observe = actor, step, int(num), observe
        self.low = torch.as_tensor(low, dtype=torch.float64).reshape(-1)
        self.high = torch.as_tensor(high, dtype=torch.float64).reshape(-1)
        self.generator = generator
        self._state_generators: list[torch.Generator] = [generator]

    def state_generators(self, batch: int) -> list[torch.Generator]:
        """The policy noise's generators of a batch's ``batch`` states
        (:func:`~mbplan.types.state_generators`)."""
        return state_generators(self._state_generators, batch)

    @torch.no_grad()
    def __call__(self, state: Tensor, horizon: int) -> Tensor:
        """``(M, H, nu)`` sequences from ``state`` ``(nx,)``, or ``(B, M, H, nu)`` from
        ``(B, nx)``: the first of each state's ``M`` follows the policy's mean action."""
        batched = state.ndim == 2
        states = state if batched else state.reshape(1, -1)
        b, m = states.shape[0], self.num
        gens = self.state_generators(b) if batched else [self.generator]
        param = next(self.actor.parameters())
        x = states.repeat_interleave(m, dim=0)  # (B M, nx): state b's rows together
        seqs = []
        for _ in range(int(horizon)):
            obs = self.observe(x) if self.observe is not None else x
            obs = obs.to(device=param.device, dtype=param.dtype)
            rows = []
            for k, g in enumerate(gens):
                own = obs[k * m : (k + 1) * m]
                sampled, _ = self.actor(own, deterministic=False, generator=g)
                mean, _ = self.actor(own[:1], deterministic=True)
                rows.append(torch.cat([mean, sampled[1:]], dim=0))
            a = torch.cat(rows) if b > 1 else rows[0]
            u = self.low.to(a) + (a + 1.0) * 0.5 * (self.high - self.low).to(a)
            seqs.append(u)
            x = self.step(x, u.to(device=x.device, dtype=x.dtype))
        out = torch.stack(seqs, dim=1).to(state.device)  # (B M, H, nu)
        return out.reshape(b, m, *out.shape[1:]) if batched else out


def policy_proposals(
    actor: nn.Module,
    step: Callable[[Tensor, Tensor], Tensor],
    *,
    num: int,
    low: Any,
    high: Any,
    observe: Observe | None = None,
    generator: torch.Generator | None = None,
) -> PolicyProposals:
    """``proposals(state, H) -> (M, H, nu)``: the policy rolled ``H`` steps through ``step``.

    The first of the ``M`` sequences follows the policy's mean action, the others sample
    it (different futures for a stochastic policy); actions are mapped from the actor's
    ``[-1, 1]`` to the bounds ``[low, high]`` the planner plans in. Called on a batch of
    states ``(B, nx)`` it proposes ``(B, M, H, nu)``, each state's noise its own
    (:class:`PolicyProposals`), which is what :class:`~mbplan.mpc.BatchMPC` asks for.

    Args:
        actor: ``actor(obs, deterministic, generator) -> (action in [-1, 1], log_prob)``.
        step: the model, ``step(states (M, nx), actions (M, nu)) -> (M, nx)`` in the
            planner's action units (known dynamics, a learned model's mean, the simulator
            one step at a time: :func:`simulator_step`).
        num: ``M >= 1``.
        low: ``(nu,)`` the planner's lower action bounds.
        high: ``(nu,)`` the planner's upper action bounds.
        observe: the observation of a model state; identity when None.
        generator: the policy noise's generator (a fixed seed when None).
    """
    if int(num) < 1:
        raise ValueError(f"num must be at least 1, got {num}")
    device = next(actor.parameters()).device
    gen = generator if generator is not None else torch.Generator(device=device).manual_seed(0)
    return PolicyProposals(actor, step, num, low, high, observe, gen)


def simulator_step(simulator: Any) -> Callable[[Tensor, Tensor], Tensor]:
    """One env step of a :class:`~mbplan.models.simulator.MujocoSimulator` from many physics
    states at once: ``step(states (M, nstate), actions (M, nu)) -> (M, nstate)``."""

    def step(states: Tensor, actions: Tensor) -> Tensor:
        out = simulator.rollout_numpy(states, actions.unsqueeze(1))  # (M, 1, nstate), reused buffer
        return torch.as_tensor(out[:, 0].copy(), dtype=states.dtype, device=states.device)

    return step
