"""Turn action sequences into costs by rolling them through a model.

The objective a planner minimises is built here from (model, step cost, terminal cost,
termination, current state). The planner never sees the model; the model never sees
the planner.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from mbplan.models.ensemble import member_groups
from mbplan.speed import Compiled
from mbplan.types import Dynamics, Objective, StepCost, TerminalCost, Termination, state_generators


class Rollout(ABC):
    """How one candidate action sequence is scored from the measured state.

    What :class:`~mbplan.mpc.MPC` is given: each rollout owns its options (particles,
    propagation, compilation) and its generator. A new way of scoring (discounted,
    value-bootstrapped) is a new subclass; MPC does not change.

    Attributes:
        state_dtype: the dtype states are measured in (None: the planner's dtype).
    """

    state_dtype: torch.dtype | None = None

    @abstractmethod
    def __call__(self, state: Tensor, actions: Tensor) -> Tensor:
        """Costs ``(N,)`` of actions ``(N, H, nu)`` from ``state (nx,)``."""

    def objective(self, state: Tensor) -> Objective:
        """The objective ``actions (N, H, nu) -> (N,)`` from a fixed start state."""
        return lambda actions: self(state, actions)


def check_discount(discount: float) -> float:
    """``discount`` as a float in ``(0, 1]``; anything else is refused by name."""
    g = float(discount)
    if not 0.0 < g <= 1.0:
        raise ValueError(f"discount must be in (0, 1], got {discount}")
    return g


def _shape_of(value: Any) -> Any:
    """A returned tensor's shape, or the type of what came back instead, for an error."""
    return tuple(value.shape) if isinstance(value, Tensor) else type(value).__name__


def _per_row(out: Any, rows: int, what: str, unit: str = "rows") -> Tensor:
    """``out`` if it is a ``(rows,)`` tensor, else a one-line error naming what came back
    (``what``: the function; ``unit``: what its batch's rows are)."""
    if not isinstance(out, Tensor) or out.shape != (rows,):
        got = _shape_of(out)
        raise ValueError(f"the {what} returned {got} for a batch of {rows} {unit}, expected ({rows},)")
    return out


def check_batch(states: Tensor, actions: Tensor) -> None:
    """Refuse a batch whose states are not ``(B, nx)`` for actions ``(B, N, H, nu)``, naming both."""
    if states.ndim != 2 or states.shape[0] != actions.shape[0]:
        raise ValueError(
            f"actions must have shape (N, H, nu) for a state (nx,), or (B, N, H, nu) for states "
            f"(B, nx); got actions {tuple(actions.shape)} and states {tuple(states.shape)}"
        )


class RolloutCost(Rollout):
    """Total cost of action sequences under a deterministic batched model.

    ``J(u) = sum_{t<H} gamma^t c(x_t, u_t, x_{t+1}) [not terminated before t] + gamma^H V(x_H)``,
    with ``x_0`` the measured state and ``x_{t+1} = f(x_t, u_t)``. After a step on which
    ``terminated`` fires, later step costs and the terminal cost are masked out.

    Args:
        dynamics: ``f(state (B, nx), action (B, nu)) -> (B, nx)``.
        cost: ``c(state, action, next_state) -> (B,)``.
        terminal_cost: optional ``V(state (B, nx)) -> (B,)``.
        terminated: optional ``done(next_state (B, nx)) -> (B,) bool``.
        compile: wrap the rollout in ``torch.compile`` (fuses the whole horizon into a
            few kernels; the first call pays the compile time; a compile that fails falls
            back to eager, saying so: :class:`~mbplan.speed.Compiled`).
        discount: ``gamma`` in ``(0, 1]``; with a learned terminal value it is the
            critic's own discount, so that ``J`` is the ``H``-step return it bootstraps.
        max_rows: the most sequences rolled out at once in a batch's call: a batch of
            ``B`` states x ``N`` sequences beyond it is rolled out a few states at a time
            (each chunk's memory is its rows x the state's size, per step).
    """

    def __init__(
        self,
        dynamics: Dynamics,
        cost: StepCost,
        *,
        terminal_cost: TerminalCost | None = None,
        terminated: Termination | None = None,
        compile: bool = False,
        discount: float = 1.0,
        max_rows: int = 1 << 20,
    ) -> None:
        if int(max_rows) < 1:
            raise ValueError(f"max_rows must be at least 1, got {max_rows}")
        self.max_rows = int(max_rows)
        self.dynamics = dynamics
        self.cost = cost
        self.terminal_cost = terminal_cost
        self.terminated = terminated
        self.discount = check_discount(discount)
        self._fn = Compiled(self._total, "the rollout") if compile else self._total
        self._checked: set[tuple[int, int, torch.dtype]] = set()

    def _check_shapes(self, state: Tensor, actions: Tensor) -> None:
        """One step of two candidates through the functions, their shapes checked, once
        per state size, action size and dtype: a measured state of the wrong size (or a
        cost of the wrong shape) is named here, not planned on, nor broadcast into an
        ``(N, N)`` total.

        Raises:
            ValueError: naming the function and the shapes it took and gave.
        """
        nx, nu = state.shape[-1], actions.shape[-1]
        key = (nx, nu, actions.dtype)
        if key in self._checked:
            return
        x, u = state.expand(2, nx), actions[:1, 0].expand(2, nu)
        nxt = self.dynamics(x, u)
        if not isinstance(nxt, Tensor) or nxt.shape != x.shape:
            raise ValueError(
                f"the dynamics took states (2, {nx}) and actions (2, {nu}) and returned {_shape_of(nxt)}: "
                f"a state must come out as it went in (is the measured state of size {nx} the model's?)"
            )
        _per_row(self.cost(x, u, nxt), 2, "step cost", "steps")
        for name, fn in (("terminal cost", self.terminal_cost), ("termination", self.terminated)):
            if fn is not None:
                _per_row(fn(nxt), 2, name, "states")
        self._checked.add(key)

    def _total(self, state: Tensor, actions: Tensor) -> Tensor:
        if actions.ndim == 4:  # a batch (B, N, H, nu): each step's (B N, nu) actions gathered
            b, n_b, h, nu = actions.shape
            n = b * n_b
            acts: Any = [actions[:, :, t].reshape(n, nu) for t in range(h)]
        else:
            n, h, _ = actions.shape
            acts = actions.transpose(0, 1)  # time-major; contiguous when the planner's buffer is
        # one start state for every row, or (a batch) each state for its N = n / B rows
        x = (
            state.expand(n, state.shape[-1])
            if state.shape[0] == 1
            else state.repeat_interleave(n // state.shape[0], 0)
        )
        total = torch.zeros(n, device=actions.device, dtype=actions.dtype)
        alive: Tensor | None = None
        for t in range(h):
            u = acts[t]
            nxt = self.dynamics(x, u)
            c = self.cost(x, u, nxt)
            if self.discount != 1.0:
                c = c * self.discount**t
            if alive is None:
                total = total + c
            else:
                total = total + torch.where(alive, c, torch.zeros_like(c))
            if self.terminated is not None:
                done = self.terminated(nxt)
                alive = ~done if alive is None else alive & ~done
            x = nxt
        if self.terminal_cost is not None:
            v = self.terminal_cost(x) * self.discount**h
            total = total + (v if alive is None else torch.where(alive, v, torch.zeros_like(v)))
        return total

    def __call__(self, state: Tensor, actions: Tensor) -> Tensor:
        """Costs ``(N,)`` of actions ``(N, H, nu)`` from ``state (nx,)``; or, for a batch,
        ``(B, N)`` of actions ``(B, N, H, nu)`` from states ``(B, nx)`` (state ``b``'s
        candidates in row ``b``, all ``B x N`` rolled out at once; each row's cost is the
        one the unbatched call gives it)."""
        if actions.ndim == 4:
            b, n, h, nu = actions.shape
            check_batch(state, actions)
            x0 = state.to(actions.dtype)
            self._check_shapes(x0[:1], actions[0])
            step = max(1, self.max_rows // n)  # states per chunk; one chunk when they all fit
            if step >= b:
                return self._fn(x0, actions).reshape(b, n)
            parts = [self._fn(x0[i : i + step], actions[i : i + step]) for i in range(0, b, step)]
            return torch.cat(parts).reshape(b, n)
        if actions.ndim != 3:
            raise ValueError(f"actions must have shape (N, H, nu), got {tuple(actions.shape)}")
        x0 = state.reshape(1, -1).to(actions.dtype)
        self._check_shapes(x0, actions)
        return self._fn(x0, actions)


class SequenceRolloutCost(Rollout):
    """Total cost of action sequences under a model that rolls whole sequences at once.

    For models such as :class:`~mbplan.models.simulator.MujocoSimulator`, whose
    ``rollout_sequences(state (nx,), actions (N, H, nu)) -> (N, H, nx)`` returns every
    visited state in one call. The step cost is then evaluated for all ``N * H``
    steps in one batch; termination masks later steps as in :class:`RolloutCost`.
    Costs are computed in the model's state dtype (float64 for MuJoCo) and returned
    in the actions' dtype.

    Args:
        model: anything with ``rollout_sequences``.
        cost: ``c(state, action, next_state) -> (B,)``.
        terminal_cost: optional ``V(state (B, nx)) -> (B,)``.
        terminated: optional ``done(next_state (B, nx)) -> (B,) bool``.
        discount: ``gamma`` in ``(0, 1]``: step ``t`` weighs ``gamma^t``, ``V(x_H)``
            ``gamma^H``, as in :class:`RolloutCost`.
    """

    state_dtype = torch.float64

    def __init__(
        self,
        model: Any,
        cost: StepCost,
        *,
        terminal_cost: TerminalCost | None = None,
        terminated: Termination | None = None,
        discount: float = 1.0,
    ) -> None:
        self.model = model
        self.cost = cost
        self.terminal_cost = terminal_cost
        self.terminated = terminated
        self.discount = check_discount(discount)

    def __call__(self, state: Tensor, actions: Tensor) -> Tensor:
        """Costs ``(N,)`` of actions ``(N, H, nu)`` from ``state (nx,)``; or ``(B, N)`` of
        actions ``(B, N, H, nu)`` from states ``(B, nx)``, all ``B x N`` rolled out in one
        call of the model's ``rollout_batch`` (each row's cost the unbatched call's)."""
        if actions.ndim == 4:
            check_batch(state, actions)
            if not hasattr(self.model, "rollout_batch"):
                raise ValueError(f"{type(self.model).__name__} rolls out one start state at a time")
            b, n, h, nu = actions.shape
            rolled = self.model.rollout_batch(state, actions)  # (B, N, H, nx)
            nxt = torch.from_numpy(np.ascontiguousarray(rolled)).to(actions.device)
            nx = nxt.shape[-1]
            starts = state.to(nxt.dtype).repeat_interleave(n, dim=0).reshape(b * n, 1, nx)
            flat = self._costs(starts, actions.reshape(b * n, h, nu), nxt.reshape(b * n, h, nx))
            return flat.reshape(b, n)
        if actions.ndim != 3:
            raise ValueError(f"actions must have shape (N, H, nu), got {tuple(actions.shape)}")
        n, h, nu = actions.shape
        nxt = self.model.rollout_sequences(state, actions)  # (N, H, nx)
        nx = nxt.shape[-1]
        return self._costs(state.reshape(1, 1, nx).to(nxt.dtype).expand(n, 1, nx), actions, nxt)

    def _costs(self, start: Tensor, actions: Tensor, nxt: Tensor) -> Tensor:
        """``(N,)`` costs of the rolled-out sequences: starts ``(N, 1, nx)``, actions
        ``(N, H, nu)``, the visited states ``(N, H, nx)``."""
        n, h, nu = actions.shape
        nx = nxt.shape[-1]
        prev = torch.cat([start, nxt[:, :-1]], dim=1)
        acts = actions.to(nxt.dtype)
        c = self.cost(prev.reshape(n * h, nx), acts.reshape(n * h, nu), nxt.reshape(n * h, nx)).reshape(n, h)
        if self.discount != 1.0:
            c = c * self.discount ** torch.arange(h, device=c.device, dtype=c.dtype)
        alive: Tensor | None = None
        if self.terminated is not None:
            done = self.terminated(nxt.reshape(n * h, nx)).reshape(n, h)
            # a step counts if no earlier step terminated; the terminating step itself counts
            ended_before = torch.cumsum(done.to(torch.int32), dim=1) - done.to(torch.int32)
            c = torch.where(ended_before == 0, c, torch.zeros_like(c))
            alive = ~done.any(dim=1)
        total = c.sum(dim=1)
        if self.terminal_cost is not None:
            v = self.terminal_cost(nxt[:, -1]) * self.discount**h
            total = total + (v if alive is None else torch.where(alive, v, torch.zeros_like(v)))
        return total.to(actions.dtype)


def rollout_states(dynamics: Dynamics, state: Tensor, actions: Tensor) -> Tensor:
    """States visited by action sequences.

    Args:
        dynamics: ``f(state (B, nx), action (B, nu)) -> (B, nx)``.
        state: ``(nx,)`` start state.
        actions: ``(N, H, nu)`` or ``(H, nu)``.

    Returns:
        ``(N, H + 1, nx)`` (or ``(H + 1, nx)``) states, the start state first.

    Raises:
        ValueError: when ``actions`` is neither ``(N, H, nu)`` nor ``(H, nu)``.
    """
    if actions.ndim not in (2, 3):
        raise ValueError(f"actions must have shape (N, H, nu) or (H, nu), got {tuple(actions.shape)}")
    single = actions.ndim == 2
    acts = actions.unsqueeze(0) if single else actions
    x = state.reshape(1, -1).to(acts.dtype).expand(acts.shape[0], -1)
    out = [x]
    for t in range(acts.shape[1]):
        x = dynamics(x, acts[:, t])
        out.append(x)
    states = torch.stack(out, dim=1)
    return states[0] if single else states


PROPAGATIONS = ("mean", "ts1", "tsinf", "expectation")

#: The most state entries (steps x rows x nx) whose step costs :class:`TrajectorySampler`
#: asks in one call: 16 MiB of float32 states, the whole horizon at PETS's sizes.
COST_BLOCK_ELEMENTS = 1 << 22


#: Rows grouped by member: ``idx (E, per)``, ``valid (E, per)`` and each state's width of ``per``.
_Groups = tuple[Tensor, Tensor, list[int]]


class TrajectorySampler(Rollout):
    """Cost of action sequences under a learned ensemble, by propagating particles.

    PETS's trajectory sampling (Chua et al. 2018, section 5): each action sequence is
    rolled out by P particles from the measured state. Propagation options:

    - ``"tsinf"``: each particle is bound to one ensemble member for the whole
      horizon and samples its next state from that member's Gaussian (TS-inf);
    - ``"ts1"``: each particle re-draws its member at every step (TS-1);
    - ``"expectation"``: each particle samples from the moment-matched mixture of all
      members (mean of the means, variance = aleatoric + epistemic);
    - ``"mean"``: deterministic, the mean of the elite members' means (one particle).

    Particle rows are grouped by member so that one batched ensemble forward serves
    all of them; each sequence's particles are spread evenly over the members. A
    sequence's cost is the mean of its particles' costs plus ``risk`` times their
    std: ``risk > 0`` is pessimistic and steers the planner away from where the
    members disagree.

    Args:
        model: a :class:`~mbplan.models.base.DynamicsModel`.
        cost: ``c(state, action, next_state) -> (B,)``.
        num_particles: P.
        propagation: one of :data:`PROPAGATIONS`.
        risk: weight of the particles' cost std.
        terminal_cost: optional ``V(x_H) -> (B,)``.
        discount: ``gamma`` in ``(0, 1]``, as in :class:`RolloutCost`.
        terminated: optional ``done(next_state) -> (B,) bool``; a particle that
            terminates stops accumulating cost.
        seed: seed of the sampler's generator (member assignment and noise).
        generator: an explicit generator instead of ``seed``.
        max_rows: the most particle rows (``B x N x P``) a batched call propagates at
            once; a larger batch is propagated a few states at a time, each state still
            drawing from its own generator, so the costs are the same.
        cost_blocks: ask ``cost`` and ``terminated`` once for a block of steps, on all
            their rows together (up to :data:`COST_BLOCK_ELEMENTS` state entries: the
            whole horizon at PETS's sizes) and, under TS-inf, in the order the rows are
            grouped by member: a few kernels in place of a few per step, and no gather
            back to row order per step. Each row's cost must depend on that row alone
            (as :data:`~mbplan.types.StepCost`'s do). False: once per step, on the rows
            in their order, for a cost whose numbers move in the last bit with how many
            rows it is given at once, as a network's products may (a learned reward; a
            task says which it is by :attr:`~mbplan.tasks.base.Task.cost_blocks`).
    """

    def __init__(
        self,
        model: Any,
        cost: StepCost,
        *,
        num_particles: int = 20,
        propagation: str = "tsinf",
        risk: float = 0.0,
        terminal_cost: TerminalCost | None = None,
        terminated: Termination | None = None,
        seed: int | None = 0,
        generator: torch.Generator | None = None,
        discount: float = 1.0,
        max_rows: int = 1 << 20,
        cost_blocks: bool = True,
    ) -> None:
        self.discount = check_discount(discount)
        self.cost_blocks = bool(cost_blocks)
        if int(max_rows) < 1:
            raise ValueError(f"max_rows must be at least 1, got {max_rows}")
        self.max_rows = int(max_rows)
        if propagation not in PROPAGATIONS:
            raise ValueError(f"unknown propagation {propagation!r}; choose one of {PROPAGATIONS}")
        self.propagation = propagation
        self.num_particles = num_particles
        self.model = model
        self.cost = cost
        self.risk = float(risk)
        self.terminal_cost = terminal_cost
        self.terminated = terminated
        if generator is None:
            generator = torch.Generator()
            generator.manual_seed(0 if seed is None else int(seed))
        self.generator = generator
        self._state_generators: list[torch.Generator] = [generator]  # a batch's, state 0 first
        #: The particles' cost std of the cheapest sequence of the last call (NaN before one).
        self.last_particle_std = math.nan
        #: The same, per state, of the last batched call.
        self.last_particle_stds: list[float] = []

    def state_generators(self, batch: int) -> list[torch.Generator]:
        """The generators of a batch's states (:func:`~mbplan.types.state_generators`):
        :attr:`generator` for state 0, so a batch of one samples what the unbatched call
        samples, and one of its own for each other state, kept from call to call."""
        return state_generators(self._state_generators, batch)

    @property
    def num_particles(self) -> int:
        """P per sequence (always 1 under ``"mean"``, which follows one trajectory)."""
        return self._num_particles

    @num_particles.setter
    def num_particles(self, value: int) -> None:
        if int(value) < 1:
            raise ValueError(f"num_particles must be at least 1, got {value}")
        self._num_particles = 1 if self.propagation == "mean" else int(value)

    def _noise(
        self, shapes: Sequence[tuple[int, ...]], gens: list[torch.Generator], like: Tensor, dim: int
    ) -> Tensor:
        """Standard normal noise, state ``b``'s block of shape ``shapes[b]`` drawn from
        ``gens[b]``, the blocks joined along ``dim``."""
        blocks = [torch.randn(s, generator=g, dtype=like.dtype) for s, g in zip(shapes, gens, strict=True)]
        noise = blocks[0] if len(blocks) == 1 else torch.cat(blocks, dim=dim)
        return noise if noise.device == like.device else noise.to(like.device)

    def _members(self, n: int, fixed: bool, generator: torch.Generator) -> Tensor:
        """Member (index into the elites) of each of one state's ``n * P`` particle rows.

        Particle ``p`` of every sequence gets member ``(p + offset) % E`` for TS-inf
        (a random offset per plan), or a fresh random permutation of the P particles
        modulo E at every step for TS-1; either way each sequence's particles are
        spread evenly over the members, so sequences are compared on equal terms.
        """
        p, e = self.num_particles, len(self.model.elites)
        if fixed:
            offset = int(torch.randint(0, e, (1,), generator=generator))
            per_seq = (torch.arange(p) + offset) % e
            return per_seq.repeat(n)
        perms = torch.argsort(torch.rand(n, p, generator=generator), dim=1)
        return (perms % e).flatten()

    def _groups(self, n: int, fixed: bool, gens: list[torch.Generator], like: Tensor) -> _Groups:
        """The rows of every state grouped by member: each state's own grouping of its
        ``n * P`` rows (its members drawn from its generator), the states' joined along
        the group dimension, so one ensemble forward serves the batch; with each state's
        width of that dimension."""
        rows = n * self.num_particles
        parts = [member_groups(self._members(n, fixed, g), len(self.model.elites)) for g in gens]
        if len(parts) == 1:
            idx, valid = parts[0]
        else:
            idx = torch.cat([i + b * rows for b, (i, _) in enumerate(parts)], dim=1)
            valid = torch.cat([v for _, v in parts], dim=1)
        return idx.to(like.device), valid.to(like.device), [int(i.shape[1]) for i, _ in parts]

    def _step(self, x: Tensor, u: Tensor, gens: list[torch.Generator]) -> Tensor:
        """One propagation step of every state's rows in row order (state ``b``'s
        ``x.shape[0] / B`` rows drawing from ``gens[b]``), for every propagation but
        TS-inf (whose rows stay grouped, :meth:`_particle_costs`): TS-1 groups anew."""
        elites = self.model.elites
        rows = x.shape[0] // len(gens)
        if self.propagation in ("mean", "expectation"):
            mean, var = self.model.predict(x, u)
            mean, var = mean[elites], var[elites]
            mix_mean = mean.mean(dim=0)
            if self.propagation == "mean":
                return mix_mean
            total_var = var.mean(dim=0) + mean.var(dim=0, unbiased=False)
            noise = self._noise([(rows, x.shape[1])] * len(gens), gens, mix_mean, dim=0)
            return mix_mean + total_var.sqrt() * noise
        idx, valid, widths = self._groups(rows // self.num_particles, False, gens, x)
        flat = idx.reshape(-1)  # index_select: the rows x[idx] takes, at a third of its cost
        xg = x.index_select(0, flat).reshape(*idx.shape, x.shape[-1])
        ug = u.index_select(0, flat).reshape(*idx.shape, u.shape[-1])
        sample = self._grouped_step(xg, ug, widths, gens)
        nxt = torch.empty_like(x)
        nxt[idx[valid]] = sample[valid]
        return nxt

    def _grouped_step(self, xg: Tensor, ug: Tensor, widths: list[int], gens: list[torch.Generator]) -> Tensor:
        """One TS step of rows grouped by member, ``(E, per, .)`` (state ``b``'s ``widths[b]``
        of ``per``): each row's sample from its member's Gaussian, ``(E, per, nx)``."""
        elites = self.model.elites
        e, n_all = len(elites), self.model.num_members
        if e < n_all:  # members outside the elites get zero rows and are ignored
            full_x = xg.new_zeros(n_all, *xg.shape[1:])
            full_u = ug.new_zeros(n_all, *ug.shape[1:])
            full_x[elites], full_u[elites] = xg, ug
            mean, var = self.model.predict(full_x, full_u)
            mean, var = mean[elites], var[elites]
        else:
            mean, var = self.model.predict(xg, ug)
        shapes = [(e, w, mean.shape[2]) for w in widths]
        return mean + var.sqrt() * self._noise(shapes, gens, mean, dim=1)

    def particle_costs(self, state: Tensor, actions: Tensor) -> Tensor:
        """Total cost of every particle: ``(N, P)`` for actions ``(N, H, nu)`` from one
        state ``(nx,)``; ``(B, N, P)`` for actions ``(B, N, H, nu)`` from states
        ``(B, nx)``, state ``b``'s particles drawn from its own generator
        (:meth:`state_generators`), so its costs do not depend on the other states."""
        if actions.ndim in (3, 4) and actions.shape[-3] == 0:
            raise ValueError(f"actions {tuple(actions.shape)} hold no sequence (N = 0): nothing to cost")
        if actions.ndim == 4:
            check_batch(state, actions)
            b, n = actions.shape[:2]
            gens = self.state_generators(b)
            step = max(1, self.max_rows // (n * self.num_particles))  # states per chunk
            if step >= b:
                return self._particle_costs(state, actions, gens)
            parts = [
                self._particle_costs(state[i : i + step], actions[i : i + step], gens[i : i + step])
                for i in range(0, b, step)
            ]
            return torch.cat(parts)
        if actions.ndim != 3:
            raise ValueError(
                f"actions must have shape (N, H, nu) or (B, N, H, nu), got {tuple(actions.shape)}"
            )
        return self._particle_costs(state.reshape(1, -1), actions[None], [self.generator])[0]

    def _particle_costs(self, states: Tensor, actions: Tensor, gens: list[torch.Generator]) -> Tensor:
        """``(B, N, P)`` particle costs of actions ``(B, N, H, nu)`` from states ``(B, nx)``.

        The states are propagated step by step; with ``cost_blocks`` the step cost and
        the termination are asked once per block of steps (see the class), on the rows
        as the propagation holds them, and gathered back to row order once a block."""
        b, n, h, nu = actions.shape
        p = self.num_particles
        rows = b * n * p
        x = states.to(actions.dtype)
        x = x.expand(rows, -1) if b == 1 else x.repeat_interleave(n * p, dim=0)
        nx = x.shape[-1]
        # (H, B * N * P, nu): state-major, then sequence, then particle
        acts = actions.permute(2, 0, 1, 3).repeat_interleave(p, dim=2).reshape(h, rows, nu)
        # TS-inf's member assignment, and so its grouping, holds for the whole horizon:
        # the particles stay grouped from step to step (one gather of the start and of
        # all the actions), the costs are taken on the grouped rows and gathered back to
        # row order once per block, each row's arithmetic the same as grouping it anew
        # every step
        grouped = self._groups(n, True, gens, x) if self.propagation == "tsinf" else None
        back: Tensor | None = None
        if grouped is not None:
            idx, valid, widths = grouped
            cur, us = x[idx].reshape(-1, nx), acts[:, idx].reshape(h, -1, nu)  # (E per, .): the layout
            back = torch.empty(rows, dtype=torch.long, device=idx.device)  # row -> its grouped place
            back[idx[valid]] = torch.arange(idx.numel(), device=idx.device).reshape(idx.shape)[valid]
        else:
            cur, us = x, acts
        total = torch.zeros(rows, device=actions.device, dtype=actions.dtype)
        alive = torch.ones(rows, device=actions.device, dtype=torch.bool)
        # steps per cost call; one (on the rows in their order) where the cost asked so
        block = max(1, COST_BLOCK_ELEMENTS // max(1, cur.shape[0] * nx)) if self.cost_blocks else 1
        x_rows = x  # without blocks: the last state in row order
        for t0 in range(0, h, block):
            t1 = min(h, t0 + block)
            seq = [cur]
            for t in range(t0, t1):
                if grouped is not None:
                    cur = self._grouped_step(cur.reshape(*idx.shape, nx), us[t].reshape(*idx.shape, nu),
                                             widths, gens).reshape(-1, nx)  # fmt: skip
                else:
                    cur = self._step(cur, us[t], gens)
                seq.append(cur)
            order = back  # how the rows the cost is asked on go back to row order (None: they are in it)
            if self.cost_blocks:
                path = torch.stack(seq)  # (k + 1, L, nx): the block's states, its start first
                prev, u, nxt = path[:-1].reshape(-1, nx), us[t0:t1].reshape(-1, nu), path[1:].reshape(-1, nx)
            else:  # the one step, on the rows in their order
                nxt = cur if back is None else cur.index_select(0, back)
                prev, u, order, x_rows = x_rows, acts[t0], None, nxt
            # one tensor for the cost and the termination (a learned task keeps the one's
            # classification for the other)
            c = _per_row(self.cost(prev, u, nxt), nxt.shape[0], "step cost").reshape(t1 - t0, -1)
            done = None
            if self.terminated is not None:
                done = _per_row(self.terminated(nxt), nxt.shape[0], "termination").reshape(t1 - t0, -1)
            if order is not None:
                c = c.index_select(1, order)
                done = None if done is None else done.index_select(1, order)
            for j in range(t1 - t0):
                cj = c[j] if self.discount == 1.0 else c[j] * self.discount ** (t0 + j)
                if done is None:  # every particle stays alive: no selection to make
                    total = total + cj
                else:
                    total = total + torch.where(alive, cj, torch.zeros_like(cj))
                    alive = alive & ~done[j]
        if self.terminal_cost is not None:
            last = cur if back is None else cur.index_select(0, back)
            v = self.terminal_cost(last) * self.discount**h
            total = total + (v if self.terminated is None else torch.where(alive, v, torch.zeros_like(v)))
        return total.reshape(b, n, p)

    def __call__(self, state: Tensor, actions: Tensor) -> Tensor:
        """Costs: mean over particles plus ``risk`` times their std; ``(N,)`` for actions
        ``(N, H, nu)`` from a state ``(nx,)``, ``(B, N)`` for ``(B, N, H, nu)`` from ``(B, nx)``."""
        pc = self.particle_costs(state, actions)
        cost = pc.mean(dim=-1)
        if self.risk != 0.0 and pc.shape[-1] > 1:
            cost = cost + self.risk * pc.std(dim=-1, unbiased=False)
        # the spread of the cheapest sequence's particles: how much the members disagree
        # about the plan the planner is about to prefer (read by PETS's trajectory plot)
        rows = pc[None] if pc.ndim == 2 else pc  # (B, N, P)
        pick = torch.nan_to_num(cost, nan=math.inf).reshape(rows.shape[0], -1).argmin(dim=1)
        cheapest = rows[torch.arange(rows.shape[0], device=rows.device), pick]  # (B, P)
        if pc.shape[-1] > 1:  # one read of all the states' spreads, not one per state
            stds = cheapest.std(dim=1, unbiased=False).tolist()
        else:
            stds = [0.0] * rows.shape[0]
        self.last_particle_std = stds[0]
        self.last_particle_stds = stds
        return cost
