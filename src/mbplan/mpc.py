"""Model predictive control: plan H steps from the measured state, act, shift, replan.

At every step (or every ``replan_every`` steps) the planner minimises the H-step cost
from the state just measured, the first action is executed, and the rest of the plan,
shifted by one and padded at the tail, is the next warm start. Because each plan starts
from a fresh measurement, MPC is feedback control even though each plan is open-loop.
``open_loop=True`` plans once and plays that plan out blindly, for comparison.
"""

from __future__ import annotations

import time
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor

from mbplan.planners.base import Planner
from mbplan.rollout import RolloutCost, SequenceRolloutCost, TrajectorySampler
from mbplan.types import Dynamics, PlanResult, StepCost, TerminalCost, Termination, as_tensor


class MPC:
    """Receding-horizon controller around any planner and batched model.

    Args:
        model: known dynamics ``f(state (B, nx), action (B, nu)) -> (B, nx)``; a
            learned :class:`~mbplan.models.base.DynamicsModel`, which is planned
            through by trajectory sampling (:class:`~mbplan.rollout.TrajectorySampler`);
            or a sequence model with ``rollout_sequences`` such as
            :class:`~mbplan.models.simulator.MujocoSimulator`
            (:class:`~mbplan.rollout.SequenceRolloutCost`), whose states are kept in
            float64.
        cost: step cost ``c(state, action, next_state) -> (B,)``.
        planner: any :class:`~mbplan.planners.base.Planner`; it owns the action bounds.
        horizon: H, steps planned ahead.
        terminal_cost: optional ``V(x_H) -> (B,)``, the cost-to-go past the window.
        terminated: optional termination ``done(next_state) -> (B,) bool``.
        replan_every: replan once every this many steps, executing the stored plan
            in between.
        open_loop: plan once after :meth:`reset` and play the plan out without
            replanning; past the horizon the pad action is returned.
        pad: how the shifted plan's tail is filled: repeat the ``"last"`` action or
            use the ``"center"`` of the bounds.
        compile: ``torch.compile`` the rollout (known dynamics only).
        num_particles: P, particles per sequence for a learned model.
        propagation: trajectory-sampling propagation for a learned model.
        risk: weight of the particles' cost std for a learned model.
        seed: seed of the trajectory sampler.
    """

    def __init__(
        self,
        model: Dynamics,
        cost: StepCost,
        planner: Planner,
        horizon: int,
        *,
        terminal_cost: TerminalCost | None = None,
        terminated: Termination | None = None,
        replan_every: int = 1,
        open_loop: bool = False,
        pad: Literal["last", "center"] = "last",
        compile: bool = False,
        num_particles: int = 20,
        propagation: str = "tsinf",
        risk: float = 0.0,
        seed: int | None = 0,
    ) -> None:
        if int(horizon) < 1:
            raise ValueError(f"horizon must be at least 1, got {horizon}")
        if int(replan_every) < 1:
            raise ValueError(f"replan_every must be at least 1, got {replan_every}")
        if pad not in ("last", "center"):
            raise ValueError(f"pad must be 'last' or 'center', got {pad!r}")
        self.planner = planner
        self.horizon = int(horizon)
        self.replan_every = int(replan_every)
        self.open_loop = open_loop
        self.pad = pad
        self.rollout: RolloutCost | TrajectorySampler | SequenceRolloutCost
        if hasattr(model, "rollout_sequences"):
            self.rollout = SequenceRolloutCost(
                model, cost, terminal_cost=terminal_cost, terminated=terminated
            )
        elif hasattr(model, "predict") and hasattr(model, "elites"):
            self.rollout = TrajectorySampler(
                model,
                cost,
                num_particles=num_particles,
                propagation=propagation,
                risk=risk,
                terminal_cost=terminal_cost,
                terminated=terminated,
                seed=seed,
            )
        else:
            self.rollout = RolloutCost(
                model, cost, terminal_cost=terminal_cost, terminated=terminated, compile=compile
            )
        self.last_result: PlanResult | None = None
        self.plan_ms: list[float] = []
        self._plan: Tensor | None = None
        self._since_plan = 0

    def reset(self) -> None:
        """Start a new episode: forget the plan, the warm start and the planner's memory."""
        self._plan = None
        self._since_plan = 0
        self.last_result = None
        self.plan_ms = []
        self.planner.reset()

    @property
    def plan(self) -> Tensor | None:
        """``(H, nu)`` the current (already shifted) plan, or None before the first act."""
        return self._plan

    def _needs_plan(self) -> bool:
        if self._plan is None:
            return True
        return not self.open_loop and self._since_plan % self.replan_every == 0

    def act(self, state: Any) -> Any:
        """Plan if due, return the first action, shift the plan by one step.

        Args:
            state: ``(nx,)`` measured state (tensor or array).

        Returns:
            ``(nu,)`` action, a numpy array when ``state`` was one, else a tensor.
        """
        planner = self.planner
        dtype = getattr(self.rollout, "state_dtype", planner.dtype)
        x = as_tensor(state, device=planner.device, dtype=dtype, name="state").reshape(-1)
        if self._needs_plan():
            t0 = time.perf_counter()
            result = planner.plan(self.rollout.objective(x), warm_start=self._plan, horizon=self.horizon)
            if planner.device.type == "cuda":
                torch.cuda.synchronize(planner.device)
            self.plan_ms.append((time.perf_counter() - t0) * 1e3)
            self.last_result = result
            self._plan = result.actions
            self._since_plan = 0
        assert self._plan is not None
        action = self._plan[0].clone()
        tail = self._plan[-1:] if self.pad == "last" else planner.center.unsqueeze(0)
        self._plan = torch.cat([self._plan[1:], tail], dim=0)
        self._since_plan += 1
        planner.advance(1)
        if isinstance(state, np.ndarray):
            return action.detach().cpu().numpy().astype(np.float32)
        return action
