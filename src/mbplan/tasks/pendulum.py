"""Gymnasium's ``Pendulum-v1`` with its equations in torch.

Observation ``(cos th, sin th, th_dot)``, torque in ``[-2, 2]``. Gymnasium's step:
``th_dot' = clip(th_dot + (3 g / (2 l) sin th + 3 / (m l^2) u) dt, -8, 8)``,
``th' = th + th_dot' dt``, cost ``angle(th)^2 + 0.1 th_dot^2 + 0.001 u^2`` on the state
*before* the step.
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch
from torch import Tensor

from mbplan.tasks.base import Task, stack_columns


class PendulumTask(Task):
    """Swing the pendulum up and hold it (Gymnasium ``Pendulum-v1``)."""

    env_id = "Pendulum-v1"
    defaults: ClassVar[dict[str, Any]] = dict(
        horizon=30, samples=1000, noise_std=1.0, temperature=1.0, iterations=5, max_steps=200
    )

    def __init__(self, **env_kwargs: Any) -> None:
        super().__init__(**env_kwargs)
        self.g = float(env_kwargs.get("g", 10.0))
        self.m, self.l, self.dt, self.max_speed = 1.0, 1.0, 0.05, 8.0

    def dynamics(self, state: Tensor, action: Tensor) -> Tensor:
        """Next observation ``(B, 3)`` from ``(B, 3)`` observations and ``(B, 1)`` torques.

        ``cos`` and ``sin`` of ``th' = th + th_dot' dt`` come from the angle-addition
        identities, so no ``atan2`` is needed (it is the slowest op on a CPU).
        """
        cos, sin = state[:, 0], state[:, 1]
        u = action[:, 0]
        acc = (3.0 * self.g / (2.0 * self.l)) * sin + (3.0 / (self.m * self.l**2)) * u
        thdot = torch.clamp(state[:, 2] + acc * self.dt, -self.max_speed, self.max_speed)
        dth = thdot * self.dt
        cd, sd = torch.cos(dth), torch.sin(dth)
        return stack_columns([cos * cd - sin * sd, sin * cd + cos * sd, thdot])

    def cost(self, state: Tensor, action: Tensor, next_state: Tensor) -> Tensor:
        """Gymnasium's cost on the pre-step state; ``atan2`` already wraps to [-pi, pi]."""
        th = torch.atan2(state[:, 1], state[:, 0])
        return th**2 + 0.1 * state[:, 2] ** 2 + 0.001 * action[:, 0] ** 2
