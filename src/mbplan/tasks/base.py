"""What a task is: a Gymnasium env plus its batched torch cost, termination and dynamics.

Costs are minimised; each env's reward is the negated step cost, negated once, here.
All torch functions take batch-first tensors of observations ``(B, nx)`` and actions
``(B, nu)`` and work on any device and floating dtype.
"""

from __future__ import annotations

import copy
import inspect
import warnings
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor

from mbplan.settings import SettingError, TaskSettings


def stack_columns(columns: list[Tensor]) -> Tensor:
    """Stack ``nx`` tensors of shape ``(B,)`` into a ``(B, nx)`` state, column-major.

    The result is the transpose of a contiguous ``(nx, B)`` buffer: a valid ``(B, nx)``
    tensor whose per-dimension slices ``x[:, i]`` are contiguous, so the next step's
    elementwise maths runs vectorised instead of strided. On a CPU this halves the cost
    of a rollout step of the small analytic models.
    """
    return torch.stack(columns, dim=0).T


@dataclass(frozen=True)
class Signal:
    """One quantity worth plotting from an observation: its name, unit and how to read it.

    Attributes:
        name: e.g. ``"forward velocity"``.
        unit: e.g. ``"m/s"`` (``""`` when it has none).
        index: the observation entry it is, or None when ``of`` computes it.
        of: ``of(observations (T, nx)) -> (T,)`` for a derived quantity (an angle from
            its sine and cosine); used when ``index`` is None.
    """

    name: str
    unit: str = ""
    index: int | None = None
    of: Callable[[np.ndarray], np.ndarray] | None = None

    def values(self, observations: np.ndarray) -> np.ndarray:
        """``(T,)`` this signal along ``observations (T, nx)``."""
        if self.index is not None:
            return observations[:, self.index]
        if self.of is None:
            raise ValueError(f"signal {self.name!r} has neither an index nor a function")
        return np.asarray(self.of(observations))

    @property
    def label(self) -> str:
        """The axis label, ``name (unit)``."""
        return f"{self.name} ({self.unit})" if self.unit else self.name


def signals_for(task: Task | None, obs_dim: int, most: int = 4) -> list[Signal]:
    """What ``trajectory.png`` draws: the task's :attr:`Task.signals`, else its first entries.

    Args:
        task: the task (None: an env known only by its observations).
        obs_dim: ``nx``.
        most: how many observation entries to draw for a task that names no signals.
    """
    if task is not None and task.signals:
        return list(task.signals)
    labels = (task.obs_labels if task is not None else None) or [f"obs[{i}]" for i in range(obs_dim)]
    return [Signal(labels[i], index=i) for i in range(min(most, obs_dim))]


# mbplan 0.1's per-agent dicts, and the agent each one's settings are for.
_OLD_SETTINGS = {
    "defaults": "plan",
    "pets_defaults": "pets",
    "mbpo_defaults": "mbpo",
    "vmpc_defaults": "vmpc",
}


def _settings_of_old_dicts(where: str, old: dict[str, Any]) -> tuple[TaskSettings, ...]:
    """0.1's ``pets_defaults={...}`` (and the rest) as ``TaskSettings``, with a DeprecationWarning."""
    names = ", ".join(sorted(old))
    warnings.warn(
        f"{where}: {names} {'is' if len(old) == 1 else 'are'} deprecated, gone in mbplan 0.3: use "
        'settings=[mbplan.TaskSettings("pets", ...), ...] (one per agent, "plan" for the planner)',
        DeprecationWarning,
        stacklevel=3,
    )
    return tuple(TaskSettings(_OLD_SETTINGS[name], **(values or {})) for name, values in old.items())


class Task(ABC):
    """A control task: the one place that knows an env.

    Subclasses set ``env_id`` and implement :meth:`cost`; tasks whose equations are
    known also implement :meth:`dynamics`, and tasks that can end early
    :meth:`terminated`. A task from plain functions: :meth:`from_functions`. What each
    entry point needs to know about the env lives here too: the planner's and each
    agent's settings for this env (:attr:`settings`, typed against the agent's config),
    PILCO's spec, the plots' observation labels. Register a task with :func:`mbplan.tasks.register` (or
    a ``mbplan.tasks`` entry point) and every entry point finds it by its id.

    Args:
        **env_kwargs: keyword arguments passed to ``gymnasium.make`` (and used by the
            task's own functions, e.g. the Cart1D target).
    """

    env_id: ClassVar[str]
    #: The settings that work for this env, one :class:`~mbplan.settings.TaskSettings`
    #: per agent (``"pets"``, ``"mbpo"``, ``"vmpc"``, ...) and ``"plan"`` for the planner
    #: of ``mbplan plan`` (horizon, samples, noise, temperature); a user's flags win.
    settings: ClassVar[Sequence[TaskSettings]] = ()
    #: :class:`~mbplan.agents.pilco.PILCOSpec` fields, for tasks PILCO can learn.
    pilco_spec: ClassVar[dict[str, Any] | None] = None
    #: Names of the observation's entries, for plots and ``trajectory.csv``.
    obs_labels: ClassVar[list[str] | None] = None
    #: The few quantities ``trajectory.png`` draws, with units (:class:`Signal`); every
    #: observation entry goes to ``trajectory.csv`` whatever is drawn.
    signals: ClassVar[Sequence[Signal]] = ()
    #: Whether :meth:`cost` and :meth:`terminated` may be asked for many steps' rows at
    #: once with the same numbers (``TrajectorySampler(cost_blocks=...)``): a pure-torch,
    #: row-by-row cost may; a network's products may round otherwise with more rows.
    cost_blocks: ClassVar[bool] = True

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        old = {name: vars(cls)[name] for name in _OLD_SETTINGS if isinstance(vars(cls).get(name), dict)}
        if old:
            cls.settings = (*cls.settings, *_settings_of_old_dicts(f"class {cls.__name__}", old))

    def __init__(self, **env_kwargs: Any) -> None:
        self.env_kwargs = env_kwargs

    def make_env(self, **kwargs: Any) -> gym.Env:
        """A fresh env with this task's settings (``kwargs`` override them)."""
        return gym.make(self.env_id, **{**self.env_kwargs, **kwargs})

    def settings_for(self, agent: str) -> dict[str, Any]:
        """This task's settings for ``agent`` (``"plan"`` for the planner's), checked; {} if none.

        Raises:
            SettingError: settings whose agent was declared after they were made and
                that its config refuses.
        """
        out: dict[str, Any] = {}
        for entry in self.settings:
            if not isinstance(entry, TaskSettings):
                raise SettingError(f"task {self.env_id!r}: settings holds {entry!r}, not a TaskSettings")
            if entry.agent == agent:
                out.update(entry)
        return out

    @classmethod
    def from_functions(
        cls,
        env: str | Callable[..., gym.Env],
        cost: Callable[[Tensor, Tensor, Tensor], Tensor],
        *,
        env_id: str | None = None,
        terminated: Callable[[Tensor], Tensor] | None = None,
        dynamics: Callable[[Tensor, Tensor], Tensor] | None = None,
        preprocess: Callable[[Tensor], Tensor] | None = None,
        cost_to_go: Callable[[Tensor], Tensor] | None = None,
        settings: Sequence[TaskSettings] = (),
        pilco_spec: dict[str, Any] | None = None,
        obs_labels: list[str] | None = None,
        signals: Sequence[Signal] = (),
        **env_kwargs: Any,
    ) -> Task:
        """A task from plain functions, without writing a subclass.

        Args:
            env: a Gymnasium id, or a factory ``env(**kwargs) -> gym.Env`` (a
                ``max_episode_steps`` keyword is applied with Gymnasium's ``TimeLimit``
                when the factory does not take it).
            cost: ``cost(state (B, nx), action (B, nu), next_state (B, nx)) -> (B,)``,
                the negated reward.
            env_id: the id the task is known by (the Gymnasium id by default; needed
                for a factory).
            terminated: ``terminated(next_state (B, nx)) -> (B,)`` bool; never by default.
            dynamics: the true ``dynamics(state, action) -> next_state``, if known.
            preprocess: model input features of observations (identity by default).
            cost_to_go: a terminal cost ``V(x_H) (B,)``, if there is one.
            settings: the planner's and the agents' settings for this env, e.g.
                ``[TaskSettings("pets", horizon=15), TaskSettings("plan", samples=200)]``.
            pilco_spec: as the class attribute of the same name.
            obs_labels: as the class attribute of the same name.
            signals: as the class attribute of the same name.
            **env_kwargs: settings of the env, passed to ``gymnasium.make`` or the factory.

        Raises:
            ValueError: a factory without ``env_id``, a ``cost`` that is not callable, or
                settings that are not :class:`~mbplan.settings.TaskSettings`.
        """
        if not callable(cost):
            raise ValueError(f"cost must be a function (state, action, next_state) -> (B,), got {cost!r}")
        if env_id is None:
            if not isinstance(env, str):
                raise ValueError("a task made from an env factory needs env_id=")
            env_id = env
        if isinstance(settings, TaskSettings | dict) or any(
            not isinstance(t, TaskSettings) for t in settings
        ):
            raise ValueError(f"task {env_id!r}: settings must be a list of TaskSettings, got {settings!r}")
        old = {name: env_kwargs.pop(name) for name in _OLD_SETTINGS if name in env_kwargs}
        if old:
            settings = (*settings, *_settings_of_old_dicts(f"Task.from_functions({env_id!r})", old))
        return FunctionTask(
            env_id, env, cost, terminated=terminated, dynamics=dynamics, preprocess=preprocess,
            cost_to_go=cost_to_go, settings=tuple(settings), pilco_spec=pilco_spec,
            obs_labels=obs_labels, signals=signals, **env_kwargs,
        )  # fmt: skip

    def check(self, env: gym.Env) -> None:
        """Check the task against its env before any data is collected.

        The spaces must be 1-D boxes; :meth:`cost` must map a batch ``(B, nx)``,
        ``(B, nu)``, ``(B, nx)`` to ``(B,)`` finite values, and :meth:`terminated` to
        ``(B,)`` booleans (tried on the env's first observation and random actions).

        Raises:
            ValueError: naming the task and the problem.
        """
        name = f"task {self.env_id!r}"
        act, obs_space = env.action_space, env.observation_space
        if not isinstance(act, gym.spaces.Box) or len(act.shape) != 1:
            raise ValueError(f"{name}: mbplan plans over continuous actions (a 1-D Box), the env has {act}")
        if not isinstance(obs_space, gym.spaces.Box) or len(obs_space.shape) != 1:
            raise ValueError(f"{name}: mbplan needs 1-D Box observations, the env has {obs_space}")
        obs, _ = env.reset(seed=0)
        b = 4
        x = torch.as_tensor(np.asarray(obs, dtype=np.float32)).reshape(1, -1).repeat(b, 1)
        low, high = (torch.as_tensor(v, dtype=torch.float32) for v in (act.low, act.high))
        u = low + (high - low) * torch.rand(b, act.shape[0], generator=torch.Generator().manual_seed(0))
        try:
            c = self.cost(x, u, x)
        except Exception as err:  # the user's function: say which failed and how
            msg = f"{name}: cost(state, action, next_state) failed on a batch of {b}: {err}"
            raise ValueError(msg) from None
        if not isinstance(c, Tensor) or tuple(c.shape) != (b,):
            got = str(tuple(c.shape)) if isinstance(c, Tensor) else type(c).__name__
            raise ValueError(f"{name}: cost must return a ({b},) tensor for a batch of {b}, got {got}")
        if not bool(torch.isfinite(c).all()):
            raise ValueError(f"{name}: cost returned NaN or inf on the env's first observation")
        try:
            done = self.terminated(x)
        except Exception as err:
            raise ValueError(f"{name}: terminated(next_state) failed on a batch of {b}: {err}") from None
        if not isinstance(done, Tensor) or tuple(done.shape) != (b,) or done.dtype != torch.bool:
            got = f"{tuple(done.shape)} {done.dtype}" if isinstance(done, Tensor) else type(done).__name__
            raise ValueError(f"{name}: terminated must return a ({b},) bool tensor, got {got}")

    def with_env_kwargs(self, **env_kwargs: Any) -> Task:
        """This task with more env settings (a copy; ``self`` is unchanged)."""
        twin = copy.copy(self)
        twin.env_kwargs = {**self.env_kwargs, **env_kwargs}
        return twin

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


class FunctionTask(Task):
    """A task whose parts are plain functions (made by :meth:`Task.from_functions`)."""

    def __init__(
        self,
        env_id: str,
        env: str | Callable[..., gym.Env],
        cost: Callable[[Tensor, Tensor, Tensor], Tensor],
        *,
        terminated: Callable[[Tensor], Tensor] | None,
        dynamics: Callable[[Tensor, Tensor], Tensor] | None,
        preprocess: Callable[[Tensor], Tensor] | None,
        cost_to_go: Callable[[Tensor], Tensor] | None,
        settings: tuple[TaskSettings, ...],
        pilco_spec: dict[str, Any] | None,
        obs_labels: list[str] | None,
        signals: Sequence[Signal] = (),
        **env_kwargs: Any,
    ) -> None:
        super().__init__(**env_kwargs)
        self.env_id = env_id  # type: ignore[misc]
        self._env, self._cost, self._terminated = env, cost, terminated
        self._dynamics, self._preprocess, self._cost_to_go = dynamics, preprocess, cost_to_go
        self.settings = settings  # type: ignore[misc]
        self.pilco_spec, self.obs_labels = pilco_spec, obs_labels  # type: ignore[misc]
        self.signals = tuple(signals)  # type: ignore[misc]

    def make_env(self, **kwargs: Any) -> gym.Env:
        settings = {**self.env_kwargs, **kwargs}
        if isinstance(self._env, str):
            return gym.make(self._env, **settings)
        steps = settings.pop("max_episode_steps", None)
        params = inspect.signature(self._env).parameters
        takes_steps = "max_episode_steps" in params or any(
            p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()
        )
        if steps is not None and takes_steps:
            settings["max_episode_steps"] = steps
            steps = None
        env = self._env(**settings)
        if not isinstance(env, gym.Env):
            got = type(env).__name__
            raise ValueError(f"the env factory of task {self.env_id!r} returned {got}, not a gym.Env")
        return gym.wrappers.TimeLimit(env, max_episode_steps=steps) if steps is not None else env

    def cost(self, state: Tensor, action: Tensor, next_state: Tensor) -> Tensor:
        return self._cost(state, action, next_state)

    def terminated(self, next_state: Tensor) -> Tensor:
        if self._terminated is None:
            return super().terminated(next_state)
        return self._terminated(next_state)

    def dynamics(self, state: Tensor, action: Tensor) -> Tensor:
        if self._dynamics is None:
            return super().dynamics(state, action)
        return self._dynamics(state, action)

    def preprocess(self, state: Tensor) -> Tensor:
        return state if self._preprocess is None else self._preprocess(state)

    def cost_to_go(self, state: Tensor) -> Tensor:
        if self._cost_to_go is None:
            return super().cost_to_go(state)
        return self._cost_to_go(state)

    @property
    def has_dynamics(self) -> bool:
        return self._dynamics is not None

    @property
    def has_cost_to_go(self) -> bool:
        return self._cost_to_go is not None

    @property
    def can_terminate(self) -> bool:
        return self._terminated is not None


class TorchTaskEnv(gym.Env[np.ndarray, np.ndarray]):
    """A Gymnasium env whose step *is* its task's torch dynamics, run in float64.

    One definition of the physics serves both the env and the planner's model, so
    they cannot drift apart; the tests check the float32 batched model against the
    env.

    Subclasses set ``observation_space``, ``action_space``, ``task`` and implement
    :meth:`_initial_state`; those that can be watched implement :meth:`_draw` and are
    made with ``render_mode="rgb_array"`` (:mod:`mbplan.video` records them).

    Args:
        render_mode: ``"rgb_array"`` for :meth:`render` to return frames, else None.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}  # noqa: RUF012 - Gymnasium declares it so
    task: Task

    def __init__(self, render_mode: str | None = None) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}"
            )
        self.render_mode = render_mode
        self._state: np.ndarray | None = None

    def _draw(self, state: np.ndarray) -> np.ndarray:
        """The frame ``(H, W, 3)`` uint8 of ``state (nx,)``."""
        raise NotImplementedError(f"{type(self).__name__} draws no frames")

    def render(self) -> np.ndarray | None:
        """The current frame ``(H, W, 3)`` uint8 with ``render_mode="rgb_array"``, else None."""
        if self.render_mode != "rgb_array":
            return None
        if self._state is None:
            raise RuntimeError("call reset() before render()")
        return self._draw(self._state)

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
