"""Tasks: Gymnasium envs with batched torch cost, termination and (known) dynamics.

Importing this package registers mbplan's own envs with Gymnasium:
``mbplan/CartPoleSwingUp-v0``, ``mbplan/PointObstacle-v0`` and ``mbplan/Cart1D-v0``.
Gymnasium's MuJoCo envs (``HalfCheetah-v5``, ``Hopper-v5``, ``InvertedPendulum-v5``,
``Reacher-v5``) have tasks too, with rewards from observations and from physics states.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from mbplan.tasks.base import Task, TorchTaskEnv
from mbplan.tasks.cart1d import Cart1DEnv, Cart1DTask
from mbplan.tasks.cartpole_swingup import CartPoleSwingUpEnv, CartPoleSwingUpTask
from mbplan.tasks.mujoco_tasks import (
    MUJOCO_TASKS,
    HalfCheetahTask,
    HopperTask,
    InvertedPendulumTask,
    MujocoTask,
    ReacherTask,
)
from mbplan.tasks.pendulum import PendulumTask
from mbplan.tasks.point_obstacle import PointObstacleEnv, PointObstacleTask

_ALL: tuple[type[Task], ...] = (PendulumTask, CartPoleSwingUpTask, PointObstacleTask, Cart1DTask)
TASKS: dict[str, type[Task]] = {t.env_id: t for t in (*_ALL, *MUJOCO_TASKS)}

_REGISTRATIONS = {
    "mbplan/CartPoleSwingUp-v0": ("mbplan.tasks.cartpole_swingup:CartPoleSwingUpEnv", 40),
    "mbplan/PointObstacle-v0": ("mbplan.tasks.point_obstacle:PointObstacleEnv", 60),
    "mbplan/Cart1D-v0": ("mbplan.tasks.cart1d:Cart1DEnv", 50),
}
for _id, (_entry, _steps) in _REGISTRATIONS.items():
    if _id not in gym.registry:
        gym.register(id=_id, entry_point=_entry, max_episode_steps=_steps)


def make_task(env_id: str, **env_kwargs: Any) -> Task:
    """The task for a Gymnasium id, with env settings shared by env and cost.

    Raises:
        ValueError: for an id mbplan has no task for.
    """
    try:
        cls = TASKS[env_id]
    except KeyError:
        known = ", ".join(sorted(TASKS))
        raise ValueError(f"unknown env id {env_id!r}; mbplan knows: {known}") from None
    return cls(**env_kwargs)


__all__ = [
    "MUJOCO_TASKS",
    "TASKS",
    "Cart1DEnv",
    "Cart1DTask",
    "CartPoleSwingUpEnv",
    "CartPoleSwingUpTask",
    "HalfCheetahTask",
    "HopperTask",
    "InvertedPendulumTask",
    "MujocoTask",
    "PendulumTask",
    "PointObstacleEnv",
    "PointObstacleTask",
    "ReacherTask",
    "Task",
    "TorchTaskEnv",
    "make_task",
]
