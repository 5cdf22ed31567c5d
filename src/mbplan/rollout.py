"""Turn action sequences into costs by rolling them through a model.

The objective a planner minimises is built here from (model, step cost, terminal cost,
termination, current state). The planner never sees the model; the model never sees
the planner.
"""

from __future__ import annotations

import torch
from torch import Tensor

from mbplan.types import Dynamics, Objective, StepCost, TerminalCost, Termination


class RolloutCost:
    """Total cost of action sequences under a deterministic batched model.

    ``J(u) = sum_{t<H} c(x_t, u_t, x_{t+1}) [not terminated before t] + V(x_H)``, with
    ``x_0`` the measured state and ``x_{t+1} = f(x_t, u_t)``. After a step on which
    ``terminated`` fires, later step costs and the terminal cost are masked out.

    Args:
        dynamics: ``f(state (B, nx), action (B, nu)) -> (B, nx)``.
        cost: ``c(state, action, next_state) -> (B,)``.
        terminal_cost: optional ``V(state (B, nx)) -> (B,)``.
        terminated: optional ``done(next_state (B, nx)) -> (B,) bool``.
        compile: wrap the rollout in ``torch.compile`` (fuses the whole horizon into a
            few kernels; the first call pays the compile time).
    """

    def __init__(
        self,
        dynamics: Dynamics,
        cost: StepCost,
        *,
        terminal_cost: TerminalCost | None = None,
        terminated: Termination | None = None,
        compile: bool = False,
    ) -> None:
        self.dynamics = dynamics
        self.cost = cost
        self.terminal_cost = terminal_cost
        self.terminated = terminated
        self._fn = torch.compile(self._total, dynamic=False) if compile else self._total

    def _total(self, state: Tensor, actions: Tensor) -> Tensor:
        n, h, _ = actions.shape
        acts = actions.transpose(0, 1)  # time-major; contiguous when the planner's buffer is
        x = state.expand(n, state.shape[-1])
        total = torch.zeros(n, device=actions.device, dtype=actions.dtype)
        alive: Tensor | None = None
        for t in range(h):
            u = acts[t]
            nxt = self.dynamics(x, u)
            c = self.cost(x, u, nxt)
            if alive is None:
                total = total + c
            else:
                total = total + torch.where(alive, c, torch.zeros_like(c))
            if self.terminated is not None:
                done = self.terminated(nxt)
                alive = ~done if alive is None else alive & ~done
            x = nxt
        if self.terminal_cost is not None:
            v = self.terminal_cost(x)
            total = total + (v if alive is None else torch.where(alive, v, torch.zeros_like(v)))
        return total

    def __call__(self, state: Tensor, actions: Tensor) -> Tensor:
        """Costs ``(N,)`` of actions ``(N, H, nu)`` from ``state (nx,)``."""
        if actions.ndim != 3:
            raise ValueError(f"actions must have shape (N, H, nu), got {tuple(actions.shape)}")
        return self._fn(state.reshape(1, -1).to(actions.dtype), actions)

    def objective(self, state: Tensor) -> Objective:
        """The objective ``actions (N, H, nu) -> (N,)`` from a fixed start state."""
        return lambda actions: self(state, actions)


def rollout_states(dynamics: Dynamics, state: Tensor, actions: Tensor) -> Tensor:
    """States visited by action sequences.

    Args:
        dynamics: ``f(state (B, nx), action (B, nu)) -> (B, nx)``.
        state: ``(nx,)`` start state.
        actions: ``(N, H, nu)`` or ``(H, nu)``.

    Returns:
        ``(N, H + 1, nx)`` (or ``(H + 1, nx)``) states, the start state first.
    """
    single = actions.ndim == 2
    acts = actions.unsqueeze(0) if single else actions
    x = state.reshape(1, -1).to(acts.dtype).expand(acts.shape[0], -1)
    out = [x]
    for t in range(acts.shape[1]):
        x = dynamics(x, acts[:, t])
        out.append(x)
    states = torch.stack(out, dim=1)
    return states[0] if single else states
