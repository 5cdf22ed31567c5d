"""A 1-D cart that must reach a target under random pushes: ``mbplan/Cart1D-v0``.

The MPC-versus-open-loop widget. Observation ``(x, v)``, force ``u`` in ``[-1, 1]``
on a 1 kg cart with linear friction; ``v' = v + (u - FRICTION v) dt``,
``x' = x + v' dt``. The real env adds a random push every step: a force drawn from
``N(0, push^2)``, which the planner's model does not know about. Cost
``(x' - target)^2 + 0.1 v'^2 + 0.01 u^2``.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import torch
from gymnasium import spaces
from torch import Tensor

from mbplan.settings import TaskSettings
from mbplan.tasks.base import Signal, Task, TorchTaskEnv


class Cart1DTask(Task):
    """Drive the cart from 0 to ``target`` and stop there.

    Args:
        target: where the cart should stop (m).
        push: std of the random push force of the real env (N); unknown to the model.
    """

    env_id = "mbplan/Cart1D-v0"
    obs_labels: ClassVar[list[str] | None] = ["x", "v"]
    signals = (Signal("position", "m", 0), Signal("velocity", "m/s", 1))
    settings = (
        TaskSettings(
            "plan", horizon=50, samples=500, noise_std=0.5, temperature=0.5, iterations=5, max_steps=50
        ),
    )
    DT, FRICTION = 0.1, 0.1

    def __init__(self, target: float = 1.0, push: float = 0.5) -> None:
        super().__init__(target=target, push=push)
        self.target = float(target)
        self.push = float(push)
        self._constants: dict[tuple[torch.device, torch.dtype], tuple[Tensor, Tensor, Tensor, Tensor]] = {}

    def _matrices(self, like: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """``A (2, 2)``, ``B (1, 2)`` with ``x' = x A + u B`` (row vectors), the goal ``(2,)`` and
        the state cost's weights ``(2,)``, on ``like``'s device and dtype (made once each).

        The step is linear: one ``addmm`` instead of a dozen elementwise ops, which is what
        a rollout of a few hundred samples spends its time on.
        """
        key = (like.device, like.dtype)
        if key not in self._constants:
            dt, keep = self.DT, 1.0 - self.FRICTION * self.DT
            kw = dict(dtype=like.dtype, device=like.device)
            self._constants[key] = (
                torch.tensor([[1.0, 0.0], [keep * dt, keep]], **kw),  # type: ignore[arg-type]
                torch.tensor([[dt * dt, dt]], **kw),  # type: ignore[arg-type]
                torch.tensor([self.target, 0.0], **kw),  # type: ignore[arg-type]
                torch.tensor([1.0, 0.1], **kw),  # type: ignore[arg-type]
            )
        return self._constants[key]

    def dynamics(self, state: Tensor, action: Tensor) -> Tensor:
        """Nominal (push-free) dynamics ``(B, 2), (B, 1) -> (B, 2)``."""
        a, b, _, _ = self._matrices(state)
        return torch.addmm(torch.mm(action.to(state.dtype), b), state, a)

    def step_with_force(self, state: Tensor, force: Tensor) -> Tensor:
        """One step under a total force ``(B,)``: ``v' = v + (u - FRICTION v) dt``, ``x' = x + v' dt``."""
        return self.dynamics(state, force.unsqueeze(1))

    def cost(self, state: Tensor, action: Tensor, next_state: Tensor) -> Tensor:
        """Quadratic cost on the reached state and the force: ``(x' - target)^2 + 0.1 v'^2 + 0.01 u^2``."""
        _, _, goal, weights = self._matrices(next_state)
        d = next_state - goal
        return torch.addmv(action[:, 0].to(d.dtype) ** 2, d * d, weights, beta=0.01)


class Cart1DEnv(TorchTaskEnv):
    """Gymnasium env of :class:`Cart1DTask`; the push is drawn from the env's own RNG."""

    task: Cart1DTask

    metadata = {"render_modes": ["rgb_array"], "render_fps": round(1 / Cart1DTask.DT)}  # noqa: RUF012

    def __init__(self, target: float = 1.0, push: float = 0.5, render_mode: str | None = None) -> None:
        super().__init__(render_mode)
        if push < 0:
            raise ValueError(f"push must be >= 0, got {push}")
        self.task = Cart1DTask(target=target, push=push)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)

    def _initial_state(self) -> np.ndarray:
        return np.zeros(2)

    def _transition(self, state: Tensor, action: Tensor) -> tuple[Tensor, dict[str, Any]]:
        push = float(self.np_random.normal(0.0, self.task.push)) if self.task.push > 0 else 0.0
        nxt = self.task.step_with_force(state, action[:, 0] + push)
        return nxt, {"push": push}

    def _draw(self, state: np.ndarray) -> np.ndarray:
        """The cart on its line and the target's flag."""
        from mbplan.tasks.drawing import CART, GOAL, INK, Canvas

        x, target = float(state[0]), self.task.target
        lo, hi = min(-0.5, x - 0.5, target - 0.5), max(1.5, x + 0.5, target + 0.5)
        half = (hi - lo) / 2
        mid = (hi + lo) / 2
        c = Canvas((mid - half, mid + half), (-half / 3, half / 3))
        c.line([(mid - half, 0.0), (mid + half, 0.0)], INK, 0.01 * half)
        c.line([(target, 0.0), (target, 0.25 * half / 1.0)], GOAL, 0.015 * half)
        c.box(x, 0.05 * half, 0.08 * half, 0.05 * half, CART)
        return c.array()
