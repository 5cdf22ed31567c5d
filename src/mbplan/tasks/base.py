"""What a task is: a Gymnasium env plus its batched torch cost, termination and dynamics.

Costs are minimised; each env's reward is the negated step cost, negated once, here.
All torch functions take batch-first tensors of observations ``(B, nx)`` and actions
``(B, nu)`` and work on any device and floating dtype.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor


def stack_columns(columns: list[Tensor]) -> Tensor:
    """Stack ``nx`` tensors of shape ``(B,)`` into a ``(B, nx)`` state, column-major.

    The result is the transpose of a contiguous ``(nx, B)`` buffer: a valid ``(B, nx)``
    tensor whose per-dimension slices ``x[:, i]`` are contiguous, so the next step's
    elementwise maths runs vectorised instead of strided. On a CPU this halves the cost
    of a rollout step of the small analytic models.
    """
    return torch.stack(columns, dim=0).T


class Task(ABC):
    """A control task.

    Subclasses set ``env_id`` and implement :meth:`cost`; tasks whose equations are
    known also implement :meth:`dynamics`, and tasks that can end early
    :meth:`terminated`.

    Args:
        **env_kwargs: keyword arguments passed to ``gymnasium.make`` (and used by the
            task's own functions, e.g. the Cart1D target).
    """

    env_id: ClassVar[str]
    #: Planner settings that work for this task: horizon, samples, noise, temperature.
    defaults: ClassVar[dict[str, Any]] = {}

    def __init__(self, **env_kwargs: Any) -> None:
        self.env_kwargs = env_kwargs

    def make_env(self, **kwargs: Any) -> gym.Env:
        """A fresh env with this task's settings (``kwargs`` override them)."""
        return gym.make(self.env_id, **{**self.env_kwargs, **kwargs})

    @abstractmethod
    def cost(self, state: Tensor, action: Tensor, next_state: Tensor) -> Tensor:
        """Step cost ``(B,)`` of ``state (B, nx)``, ``action (B, nu)``, ``next_state (B, nx)``."""

    def dynamics(self, state: Tensor, action: Tensor) -> Tensor:
        """True next observation ``(B, nx)``; raises if the task has no known equations."""
        raise NotImplementedError(f"{self.env_id} has no known torch dynamics")

    @property
    def has_dynamics(self) -> bool:
        """Whether :meth:`dynamics` is implemented."""
        return type(self).dynamics is not Task.dynamics

    def terminated(self, next_state: Tensor) -> Tensor:
        """``(B,)`` bool, True where an episode ends at ``next_state``; never by default."""
        return torch.zeros(next_state.shape[0], dtype=torch.bool, device=next_state.device)

    def preprocess(self, state: Tensor) -> Tensor:
        """Model input features of observations ``(..., nx) -> (..., feature_dim)``.

        Identity by default; tasks with unbounded angles give their sin and cos.
        """
        return state

    def feature_dim(self, obs_dim: int) -> int:
        """Size of :meth:`preprocess`'s output for ``obs_dim`` observations."""
        return int(self.preprocess(torch.zeros(1, obs_dim)).shape[-1])

    def cost_to_go(self, state: Tensor) -> Tensor:
        """A heuristic terminal cost ``V(x_H)`` ``(B,)``; raises if the task has none."""
        raise NotImplementedError(f"{self.env_id} has no cost-to-go heuristic")

    @property
    def has_cost_to_go(self) -> bool:
        """Whether :meth:`cost_to_go` is implemented."""
        return type(self).cost_to_go is not Task.cost_to_go

    @property
    def can_terminate(self) -> bool:
        """Whether :meth:`terminated` can ever be True."""
        return type(self).terminated is not Task.terminated


class TorchTaskEnv(gym.Env[np.ndarray, np.ndarray]):
    """A Gymnasium env whose step *is* its task's torch dynamics, run in float64.

    One definition of the physics serves both the env and the planner's model, so
    they cannot drift apart; the tests check the float32 batched model against the
    env.

    Subclasses set ``observation_space``, ``action_space``, ``task`` and implement
    :meth:`_initial_state`.
    """

    metadata = {"render_modes": []}  # noqa: RUF012 - Gymnasium declares it so
    task: Task

    def __init__(self) -> None:
        self._state: np.ndarray | None = None

    def _initial_state(self) -> np.ndarray:
        raise NotImplementedError

    def _transition(self, state: Tensor, action: Tensor) -> tuple[Tensor, dict[str, Any]]:
        """The real env's next state ``(1, nx)`` and step info; the task's model by default.

        Envs with a disturbance the model does not know (Cart1D's push) override this.
        """
        return self.task.dynamics(state, action), {}

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self._state = self._initial_state().astype(np.float64)
        return self._state.astype(np.float32), {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        space = self.action_space
        assert isinstance(space, gym.spaces.Box)
        a = np.asarray(action, dtype=np.float64).reshape(space.shape)
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action holds NaN or inf: {a}")
        a = np.clip(a, space.low, space.high)
        x = torch.as_tensor(self._state, dtype=torch.float64).unsqueeze(0)
        u = torch.as_tensor(a, dtype=torch.float64).unsqueeze(0)
        nxt, info = self._transition(x, u)
        cost = float(self.task.cost(x, u, nxt)[0])
        terminated = bool(self.task.terminated(nxt)[0])
        self._state = nxt[0].numpy()
        return self._state.astype(np.float32), -cost, terminated, False, info

    @property
    def state(self) -> np.ndarray:
        """The full float64 state (the observation before the float32 cast)."""
        if self._state is None:
            raise RuntimeError("call reset() first")
        return self._state.copy()

    def set_state(self, state: Any) -> None:
        """Put the env in ``state (nx,)``; used by tests that step env and model alike."""
        s = np.asarray(state, dtype=np.float64).reshape(self.observation_space.shape or (-1,))
        self._state = s
