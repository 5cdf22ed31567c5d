"""A task defined outside mbplan: a point mass pushed to a target, with its own torch reward.

This is what a user writes to bring their own problem: a Gymnasium env, a batched
torch cost (the negated reward), and, if known, the dynamics. mbplan finds it by its
id once registered, or by ``module:attr`` on the command line:

    mbplan plan --env examples.point_mass:TASK --planner cem --out runs/point_mass
    mbplan train pets --env examples.point_mass:TASK --episodes 5 --out runs/point_mass_pets
    mbplan train mbpo --env examples.point_mass:TASK --steps 2000 --out runs/point_mass_mbpo
    mbplan train sac --env examples.point_mass:TASK --steps 5000 --out runs/point_mass_sac
    mbplan plan --env examples.point_mass:TASK --video --out runs/point_mass_video  # its own frames

(run from the repository root, or with it on ``PYTHONPATH``). From Python::

    from examples.point_mass import TASK
    from mbplan.agents import PETS, PETSConfig

    PETS(PETSConfig.for_env(TASK, episodes=5), "runs/pm", task=TASK).train()
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor

import mbplan

DT = 0.1
TARGET = (1.0, 0.5)
STEPS = 50  # episode length: a TimeLimit the task puts around the env


def dynamics(state: Tensor, action: Tensor) -> Tensor:
    """``(B, 4)`` states ``(px, py, vx, vy)`` and ``(B, 2)`` forces to the next states."""
    pos, vel = state[:, :2], state[:, 2:]
    vel = 0.95 * vel + DT * action.to(state.dtype)
    return torch.cat([pos + DT * vel, vel], dim=1)


def cost(state: Tensor, action: Tensor, next_state: Tensor) -> Tensor:
    """Squared distance of the next position to the target, plus a small force penalty: ``(B,)``."""
    target = torch.tensor(TARGET, dtype=next_state.dtype, device=next_state.device)
    return ((next_state[:, :2] - target) ** 2).sum(dim=1) + 0.01 * (action.to(next_state.dtype) ** 2).sum(
        dim=1
    )


class PointMassEnv(gym.Env[np.ndarray, np.ndarray]):
    """The point mass as a Gymnasium env; its step is the torch dynamics above, in float64."""

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": round(1 / DT)}  # noqa: RUF012

    def __init__(self, start_spread: float = 0.1, render_mode: str | None = None) -> None:
        self.render_mode = render_mode  # "rgb_array": --video records it
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (4,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.start_spread = float(start_spread)
        self._state = np.zeros(4)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self._state = self.np_random.normal(0.0, self.start_spread, 4)
        return self._state.astype(np.float32), {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0).reshape(1, 2)
        x = torch.as_tensor(self._state, dtype=torch.float64).reshape(1, 4)
        nxt = dynamics(x, torch.as_tensor(a))
        reward = -float(cost(x, torch.as_tensor(a), nxt)[0])
        self._state = nxt[0].numpy()
        return self._state.astype(np.float32), reward, False, False, {}

    def render(self) -> np.ndarray | None:
        """The point and the target, ``(H, W, 3)`` uint8, with ``render_mode="rgb_array"``."""
        if self.render_mode != "rgb_array":
            return None
        from mbplan.tasks.drawing import CART, GOAL, Canvas

        c = Canvas((-1.5, 1.5), (-1.0, 1.0))
        c.ring(*TARGET, 0.07, GOAL)
        c.disc(float(self._state[0]), float(self._state[1]), 0.05, CART)
        return c.array()

    # read by mbplan's SAC and MBPO checkpoints to resume an episode where it was
    @property
    def state(self) -> np.ndarray:
        return self._state.copy()

    def set_state(self, state: Any) -> None:
        self._state = np.asarray(state, dtype=np.float64).reshape(4)


TASK = mbplan.Task.from_functions(
    PointMassEnv,
    cost,
    env_id="examples/PointMass-v0",
    dynamics=dynamics,
    settings=[
        mbplan.TaskSettings("plan", horizon=15, samples=200, iterations=3, noise_std=0.5, temperature=0.1),
        mbplan.TaskSettings(
            "pets", horizon=15, hidden=64, depth=2, population=200, iterations=3, particles=10
        ),
        mbplan.TaskSettings(
            "mbpo",
            total_steps=2000,
            epoch_length=250,
            learning_starts=250,
            eval_every=250,
            model_train_freq=250,
            rollout_schedule=(1, 15, 3, 3),
            model_patience=25,
            model_improvement="mean",
            model_max_holdout=None,
        ),
    ],  # fmt: skip
    obs_labels=["px", "py", "vx", "vy"],
    max_episode_steps=STEPS,
)
