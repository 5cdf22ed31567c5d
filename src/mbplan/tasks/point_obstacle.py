"""A 2-D point mass that must reach a goal past a wall: ``mbplan/PointObstacle-v0``.

The lecture's first widget. Observation ``(px, py, vx, vy)``; action an acceleration
in ``[-1, 1]^2`` scaled by ``ACCEL``; semi-implicit Euler with each velocity component
limited to ``[-MAX_SPEED, MAX_SPEED]``. The wall is the box ``|px| <= 0.1``,
``|py| <= 0.6`` between the start ``(-1, 0)`` and the goal ``(1, 0)``. A step that
would enter the wall is blocked: the point stays where it was and stops, and the step
costs ``COLLISION_COST`` extra. At most 0.1 m is covered per step, so the 0.2 m wall
cannot be tunnelled through.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import torch
from gymnasium import spaces
from torch import Tensor

from mbplan.settings import TaskSettings
from mbplan.tasks.base import Signal, Task, TorchTaskEnv


class PointObstacleTask(Task):
    """Reach the goal at ``(1, 0)`` from ``(-1, 0)`` without touching the wall."""

    env_id = "mbplan/PointObstacle-v0"
    obs_labels: ClassVar[list[str] | None] = ["px", "py", "vx", "vy"]
    signals = (
        Signal("x", "m", 0),
        Signal("y", "m", 1),
        Signal("speed", "m/s", of=lambda o: np.hypot(o[:, 2], o[:, 3])),
    )
    settings = (
        TaskSettings(
            "plan", horizon=30, samples=500, noise_std=1.0, temperature=1.0, iterations=5, max_steps=60
        ),
    )
    DT, ACCEL, MAX_SPEED = 0.1, 2.0, 1.0
    WALL_HALF_WIDTH, WALL_HALF_HEIGHT = 0.1, 0.6
    START, GOAL = (-1.0, 0.0), (1.0, 0.0)
    COLLISION_COST, ACTION_COST = 10.0, 0.01
    COST_TO_GO_STEPS = 5.0

    def _proposal(self, state: Tensor, action: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Unblocked next position and velocity, and whether that position is in the wall."""
        v = torch.clamp(state[:, 2:] + self.ACCEL * self.DT * action, -self.MAX_SPEED, self.MAX_SPEED)
        p = state[:, :2] + v * self.DT
        hit = (p[:, 0].abs() <= self.WALL_HALF_WIDTH) & (p[:, 1].abs() <= self.WALL_HALF_HEIGHT)
        return p, v, hit

    def in_collision(self, state: Tensor, action: Tensor) -> Tensor:
        """``(B,)`` bool: the step from ``state`` with ``action`` hits the wall."""
        return self._proposal(state, action)[2]

    def dynamics(self, state: Tensor, action: Tensor) -> Tensor:
        """``(B, 4), (B, 2) -> (B, 4)``; blocked steps keep the position, zero the velocity."""
        p, v, hit = self._proposal(state, action)
        blocked = hit.unsqueeze(1)
        p = torch.where(blocked, state[:, :2], p)
        v = torch.where(blocked, torch.zeros_like(v), v)
        return torch.cat([p, v], dim=1)

    def goal_distance(self, state: Tensor) -> Tensor:
        """``(B,)`` Euclidean distance of the point from the goal."""
        goal = torch.tensor(self.GOAL, dtype=state.dtype, device=state.device)
        return torch.linalg.vector_norm(state[:, :2] - goal, dim=1)

    def cost_to_go(self, state: Tensor) -> Tensor:
        """A heuristic terminal cost V(x): squared length of the shortest path to the goal.

        The path goes straight when the segment to the goal clears the (slightly
        inflated) wall, else over the nearer wall end. Scaled by ``COST_TO_GO_STEPS``
        so that it is comparable to the step costs it replaces past the horizon.

        Args:
            state: ``(B, 4)``.

        Returns:
            ``(B,)``.
        """
        p = state[:, :2]
        gx, gy = self.GOAL
        margin = 0.05
        hw, hh = self.WALL_HALF_WIDTH + margin, self.WALL_HALF_HEIGHT + margin
        dx = torch.clamp(gx - p[:, 0], min=1e-6)

        def y_at(xq: float) -> Tensor:  # height of the segment p -> goal at x = xq
            xs = torch.clamp(torch.full_like(p[:, 0], xq), min=p[:, 0])
            return p[:, 1] + (xs - p[:, 0]) / dx * (gy - p[:, 1])

        blocked = (p[:, 0] < hw) & ((y_at(-hw).abs() <= hh) | (y_at(hw).abs() <= hh))
        cy = torch.where(p[:, 1] >= 0, hh, -hh)
        to_right_corner = torch.sqrt((gx - hw) ** 2 + (gy - cy) ** 2)
        from_left = torch.sqrt((p[:, 0] + hw) ** 2 + (p[:, 1] - cy) ** 2) + 2 * hw
        from_band = torch.sqrt((hw - p[:, 0]) ** 2 + (p[:, 1] - cy) ** 2)
        via = torch.where(p[:, 0] < -hw, from_left, from_band) + to_right_corner
        direct = self.goal_distance(state)
        length = torch.where(blocked, via, direct)
        return self.COST_TO_GO_STEPS * length**2

    def cost(self, state: Tensor, action: Tensor, next_state: Tensor) -> Tensor:
        """Squared goal distance, a small action cost and the collision penalty."""
        hit = self.in_collision(state, action).to(state.dtype)
        return (
            self.goal_distance(next_state) ** 2
            + self.ACTION_COST * (action**2).sum(dim=1)
            + self.COLLISION_COST * hit
        )


class PointObstacleEnv(TorchTaskEnv):
    """Gymnasium env of :class:`PointObstacleTask`; ``info["collision"]`` flags a wall hit."""

    task: PointObstacleTask

    metadata = {"render_modes": ["rgb_array"], "render_fps": round(1 / PointObstacleTask.DT)}  # noqa: RUF012

    def __init__(self, start_noise: float = 0.05, render_mode: str | None = None) -> None:
        super().__init__(render_mode)
        self.task = PointObstacleTask()
        self.start_noise = float(start_noise)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(4,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)

    def _initial_state(self) -> np.ndarray:
        p = np.array(self.task.START) + self.np_random.uniform(-1, 1, 2) * self.start_noise
        return np.concatenate([p, np.zeros(2)])

    def _transition(self, state: Tensor, action: Tensor) -> tuple[Tensor, dict[str, Any]]:
        nxt = self.task.dynamics(state, action)
        return nxt, {
            "collision": bool(self.task.in_collision(state, action)[0]),
            "goal_distance": float(self.task.goal_distance(nxt)[0]),
        }

    def _draw(self, state: np.ndarray) -> np.ndarray:
        """The wall, the start, the goal and the point."""
        from mbplan.tasks.drawing import CART, GOAL, INK, WALL, Canvas

        t = self.task
        c = Canvas((-1.5, 1.5), (-1.0, 1.0))
        c.box(0.0, 0.0, t.WALL_HALF_WIDTH, t.WALL_HALF_HEIGHT, WALL)
        c.ring(*t.START, 0.05, INK)
        c.ring(*t.GOAL, 0.07, GOAL)
        c.disc(float(state[0]), float(state[1]), 0.05, CART)
        return c.array()
