"""PILCO's cart-pole swing-up (Deisenroth & Rasmussen 2011), as ``mbplan/CartPoleSwingUp-v0``.

Cart 0.5 kg, pole 0.5 kg and 0.5 m long (uniform rod), cart friction 0.1 N/(m/s),
g = 9.82 m/s^2, force ``|F| <= 10`` N held for dt = 0.1 s, 40 steps (4 s). The
observation is ``(x, x_dot, theta, theta_dot)`` with ``theta = 0`` hanging down and
``theta = pi`` upright (not wrapped). The equations of motion are those of PILCO's
``dynamics_cp.m``; the env integrates them with four RK4 sub-steps per control step.
The step cost is ``1 - exp(-d^2 / (2 * 0.25^2))`` with ``d`` the distance of the pole
tip, at ``(x + l sin theta, -l cos theta)``, from its upright position ``(0, l)``,
evaluated at the state reached by the step.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import torch
from gymnasium import spaces
from torch import Tensor

from mbplan.settings import TaskSettings
from mbplan.tasks.base import Signal, Task, TorchTaskEnv, stack_columns


class CartPoleSwingUpTask(Task):
    """Swing the pole up from hanging down and balance it with the cart near 0."""

    env_id = "mbplan/CartPoleSwingUp-v0"
    settings = (
        # CEM 200 x 5 (it holds the swing-up 5 of 5 through the true dynamics, iCEM 2-3) and
        # refits on all the transitions for 1 000 epochs (no holdout: 4-20 rows stopped the
        # fits with 5-10x the open-loop error); 4 of 5 seeds solved within 10 episodes,
        # against 3 of 5 with the holdout refits (BENCHMARKS.md, issue 24).
        TaskSettings(
            "pets",
            horizon=25,
            hidden=200,
            depth=3,
            planner="cem",
            population=200,
            holdout_ratio=0.0,
            epochs=1000,
            patience=1000,
        ),
        TaskSettings(
            "plan", horizon=25, samples=500, noise_std=5.0, temperature=0.1, iterations=5, max_steps=40
        ),
    )
    obs_labels: ClassVar[list[str] | None] = ["x", "x_dot", "theta", "theta_dot"]
    signals = (Signal("pole angle (0 down, pi up)", "rad", 2), Signal("cart position", "m", 0))
    #: PILCO's cart-pole: dt 0.1 s, 4 s, x_0 ~ N(0, 0.1^2 I) hanging down, |F| <= 10 N,
    #: cost width 0.25 on the tip's distance from upright.
    pilco_spec: ClassVar[dict[str, Any] | None] = dict(
        angles=[2], policy_inputs=[0, 1, 3, 4, 5], dyn_inputs=[0, 1, 3, 4, 5], cost_inputs=[0, 4, 5],
        cost_target=[0.0, 0.0, -1.0], cost_matrix=[[1.0, 0.5, 0.0], [0.0, 0.0, -0.5]], cost_width=0.25,
        u_max=[10.0], horizon=40, init_mean=[0.0, 0.0, 0.0, 0.0], init_std=0.1, dt=0.1,
        labels=["x (m)", "x_dot (m/s)", "theta (rad)", "theta_dot (rad/s)"],
    )  # fmt: skip
    M_CART, M_POLE, LENGTH, FRICTION, G, DT = 0.5, 0.5, 0.5, 0.1, 9.82, 0.1
    SUBSTEPS = 4
    COST_WIDTH = 0.25

    def _derivative(self, s: Tensor, force: Tensor) -> Tensor:
        m, big_m, l_, b, g = self.M_POLE, self.M_CART, self.LENGTH, self.FRICTION, self.G
        xd, th, thd = s[:, 1], s[:, 2], s[:, 3]
        sin, cos = torch.sin(th), torch.cos(th)
        thd2, cos2 = thd.square(), cos.square()  # what ** 2 computes, without its Python wrapper
        xdd = (2 * m * l_ * thd2 * sin + 3 * m * g * sin * cos + 4 * force - 4 * b * xd) / (
            4 * (big_m + m) - 3 * m * cos2
        )
        thdd = (-3 * m * l_ * thd2 * sin * cos - 6 * (big_m + m) * g * sin - 6 * (force - b * xd) * cos) / (
            4 * l_ * (m + big_m) - 3 * m * l_ * cos2
        )
        return stack_columns([xd, xdd, thd, thdd])

    def dynamics(self, state: Tensor, action: Tensor) -> Tensor:
        """RK4 over dt with the force held; ``(B, 4), (B, 1) -> (B, 4)``."""
        f = action[:, 0]
        h = self.DT / self.SUBSTEPS
        s = state
        for _ in range(self.SUBSTEPS):
            k1 = self._derivative(s, f)
            k2 = self._derivative(s + 0.5 * h * k1, f)
            k3 = self._derivative(s + 0.5 * h * k2, f)
            k4 = self._derivative(s + h * k3, f)
            s = s + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
        return s

    def preprocess(self, state: Tensor) -> Tensor:
        """``(x, x_dot, theta_dot, sin theta, cos theta)``: the angle is unbounded."""
        th = state[..., 2:3]
        return torch.cat([state[..., :2], state[..., 3:4], torch.sin(th), torch.cos(th)], dim=-1)

    def tip_distance_sq(self, state: Tensor) -> Tensor:
        """``d^2`` of the pole tip from upright, ``(B,)``."""
        l_ = self.LENGTH
        dx = state[:, 0] + l_ * torch.sin(state[:, 2])
        dy = l_ + l_ * torch.cos(state[:, 2])
        return dx.square() + dy.square()

    def cost(self, state: Tensor, action: Tensor, next_state: Tensor) -> Tensor:
        """Saturating cost of the tip distance at ``next_state``, in [0, 1)."""
        return 1.0 - torch.exp(-self.tip_distance_sq(next_state) / (2 * self.COST_WIDTH**2))


class CartPoleSwingUpEnv(TorchTaskEnv):
    """Gymnasium env of :class:`CartPoleSwingUpTask`; start ``N(0, 0.1^2 I)``, pole down."""

    task: CartPoleSwingUpTask

    metadata = {"render_modes": ["rgb_array"], "render_fps": round(1 / CartPoleSwingUpTask.DT)}  # noqa: RUF012

    def __init__(self, init_std: float = 0.1, render_mode: str | None = None) -> None:
        super().__init__(render_mode)
        self.task = CartPoleSwingUpTask()
        self.init_std = float(init_std)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(4,), dtype=np.float32)
        self.action_space = spaces.Box(-10.0, 10.0, shape=(1,), dtype=np.float32)

    def _initial_state(self) -> np.ndarray:
        return self.np_random.normal(0.0, self.init_std, size=4)

    def _draw(self, state: np.ndarray) -> np.ndarray:
        """The cart on its track, the pole, and a ring where the tip should be (upright)."""
        from mbplan.tasks.drawing import CART, GOAL, INK, POLE, Canvas

        length = self.task.LENGTH
        x, theta = float(state[0]), float(state[2])
        view = max(1.5, abs(x) + 0.8)  # widen the view to keep a runaway cart in sight
        c = Canvas((-view, view), (-view * 2 / 3, view * 2 / 3))
        c.line([(-view, 0.0), (view, 0.0)], INK, 0.01)
        c.ring(0.0, length, 0.06, GOAL)
        c.box(x, 0.0, 0.15, 0.07, CART)
        tip = (x + length * np.sin(theta), -length * np.cos(theta))
        c.line([(x, 0.0), tip], POLE, 0.04)
        c.disc(*tip, 0.03, POLE)
        return c.array()
