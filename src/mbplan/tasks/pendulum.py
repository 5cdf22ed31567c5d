"""Gymnasium's ``Pendulum-v1`` with its equations in torch.

Observation ``(cos th, sin th, th_dot)``, torque in ``[-2, 2]``. Gymnasium's step:
``th_dot' = clip(th_dot + (3 g / (2 l) sin th + 3 / (m l^2) u) dt, -8, 8)``,
``th' = th + th_dot' dt``, cost ``angle(th)^2 + 0.1 th_dot^2 + 0.001 u^2`` on the state
*before* the step.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np
import torch
from torch import Tensor

from mbplan.settings import TaskSettings
from mbplan.tasks.base import Signal, Task, stack_columns


class PendulumTask(Task):
    """Swing the pendulum up and hold it (Gymnasium ``Pendulum-v1``)."""

    env_id = "Pendulum-v1"
    settings = (
        TaskSettings("pets", horizon=20, hidden=200, depth=3),
        TaskSettings(
            "mbpo",
            total_steps=3000,
            epoch_length=250,
            learning_starts=250,
            eval_every=250,
            rollout_schedule=(1, 15, 5, 5),
            model_train_freq=100,
            model_patience=25,
            model_stop_on="nll",
            model_min_improvement=0.0,
            model_improvement="mean",
            model_max_holdout=None,
            gradient_steps=30,
        ),
        TaskSettings(
            "plan", horizon=30, samples=1000, noise_std=1.0, temperature=1.0, iterations=5, max_steps=200
        ),
    )
    obs_labels: ClassVar[list[str] | None] = ["cos th", "sin th", "th_dot"]
    signals = (
        Signal("angle from upright", "rad", of=lambda o: np.arctan2(o[:, 1], o[:, 0])),
        Signal("angular velocity", "rad/s", 2),
    )
    #: Gymnasium's pendulum started hanging down: |u| <= 2, 3 s at 0.05 s, cost width
    #: 0.5 on the tip of the 1 m pole.
    pilco_spec: ClassVar[dict[str, Any] | None] = dict(
        angles=[0], policy_inputs=[1, 2, 3], dyn_inputs=[1, 2, 3], cost_inputs=[2, 3], cost_target=[0.0, 1.0],
        cost_matrix=[[1.0, 0.0], [0.0, 1.0]], cost_width=0.5, u_max=[2.0], horizon=60,
        init_mean=[math.pi, 0.0], init_std=0.1, dt=0.05, labels=["theta (rad)", "theta_dot (rad/s)"],
    )  # fmt: skip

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
        return th.square() + 0.1 * state[:, 2].square() + 0.001 * action[:, 0].square()
