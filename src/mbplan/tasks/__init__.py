"""Tasks: Gymnasium envs with batched torch cost, termination and (known) dynamics.

Importing this package registers mbplan's own envs with Gymnasium:
``mbplan/CartPoleSwingUp-v0``, ``mbplan/PointObstacle-v0`` and ``mbplan/Cart1D-v0``.
Gymnasium's MuJoCo envs (``HalfCheetah-v5``, ``Hopper-v5``, ``InvertedPendulum-v5``,
``Reacher-v5``) have tasks too, with rewards from observations and from physics states.

A user's task (a :class:`Task` subclass, or :meth:`Task.from_functions`) is found by
its id once it is registered (:func:`register`, or an entry point in the
``mbplan.tasks`` group of an installed package), or named as ``module:attr``.
"""

from __future__ import annotations

import inspect
import numbers
import os
import sys
from typing import Any

import gymnasium as gym

from mbplan.settings import claim_name
from mbplan.tasks.base import FunctionTask, Task, TorchTaskEnv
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
TASKS: dict[str, type[Task] | Task] = {t.env_id: t for t in (*_ALL, *MUJOCO_TASKS)}
"""Every task mbplan can find by id: classes (built with the env settings) or instances."""
ENTRY_POINT_GROUP = "mbplan.tasks"
"""The entry-point group through which an installed package adds its tasks."""
_loaded_entry_points = False

_REGISTRATIONS = {
    "mbplan/CartPoleSwingUp-v0": ("mbplan.tasks.cartpole_swingup:CartPoleSwingUpEnv", 40),
    "mbplan/PointObstacle-v0": ("mbplan.tasks.point_obstacle:PointObstacleEnv", 60),
    "mbplan/Cart1D-v0": ("mbplan.tasks.cart1d:Cart1DEnv", 50),
}
for _id, (_entry, _steps) in _REGISTRATIONS.items():
    if _id not in gym.registry:
        gym.register(id=_id, entry_point=_entry, max_episode_steps=_steps)


def register(task: Task | type[Task], *, replace: bool = False) -> Task | type[Task]:
    """Make a task findable by its id from every entry point (Python and CLI).

    Args:
        task: a :class:`Task` subclass (built with each caller's env settings) or an
            instance (e.g. from :meth:`Task.from_functions`).
        replace: allow taking an id that another task holds.

    Returns:
        ``task``, so it can be used as a class decorator.

    Raises:
        ValueError: ``task`` is not a task, has no id, or its id is taken.
    """
    if not (isinstance(task, Task) or (isinstance(task, type) and issubclass(task, Task))):
        raise ValueError(f"register takes a Task subclass or instance, got {task!r}")
    env_id = getattr(task, "env_id", None)
    if not isinstance(env_id, str) or not env_id:
        raise ValueError(f"task {task!r} has no env_id")
    claim_name(TASKS, env_id, task, noun="task id", replace=replace)
    return task


def _name(task: Task | type[Task]) -> str:
    cls = task if isinstance(task, type) else type(task)
    return f"{cls.__module__}.{cls.__qualname__}"


def _load_entry_points() -> None:
    """Register the tasks installed packages declare under ``mbplan.tasks`` (once)."""
    global _loaded_entry_points
    if _loaded_entry_points:
        return
    _loaded_entry_points = True
    from importlib.metadata import entry_points

    for ep in entry_points(group=ENTRY_POINT_GROUP):
        obj = ep.load()
        task = obj() if callable(obj) and not isinstance(obj, type) and not isinstance(obj, Task) else obj
        if getattr(task, "env_id", None) not in TASKS:
            register(task)


def load_reference(ref: str) -> Task:
    """The task a ``module:attr`` reference names (a task, a Task subclass, or a function
    returning a task), registered under its id.

    Raises:
        ValueError: the module cannot be imported, has no such attribute, or it is not a task.
    """
    import importlib

    module_name, _, attr = ref.partition(":")
    if os.getcwd() not in sys.path:  # as `python -m` would: the user's module beside them
        sys.path.append(os.getcwd())
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise ValueError(f"--env {ref}: cannot import {module_name!r} ({err})") from None
    try:
        obj: Any = getattr(module, attr)
    except AttributeError:
        raise ValueError(f"--env {ref}: module {module_name!r} has no {attr!r}") from None
    if isinstance(obj, type) and issubclass(obj, Task):
        obj = obj()
    elif callable(obj) and not isinstance(obj, Task):
        obj = obj()
    if not isinstance(obj, Task):
        raise ValueError(f"--env {ref}: {attr!r} is {type(obj).__name__}, not a mbplan Task")
    if TASKS.get(obj.env_id) is not obj:
        held = TASKS.get(obj.env_id)
        if held is None or _name(held) != _name(obj):  # the same task loaded again is fine
            register(obj)
        else:
            TASKS[obj.env_id] = obj
    return obj


def find_task(env: str | Task) -> Task | None:
    """The task for ``env`` if mbplan has one (None for a Gymnasium id it has none for).

    Raises:
        ValueError: a ``module:attr`` reference that does not name a task.
    """
    if isinstance(env, Task):
        return env
    if env not in TASKS:
        _load_entry_points()
    if env in TASKS or ":" in env:
        return make_task(env)
    return None


def resolve_reward(env: str | Task, reward: str | None) -> str | None:
    """``reward="auto"``: the task's reward where mbplan has a task for ``env``, else learned."""
    if reward != "auto":
        return reward
    return "task" if find_task(env) is not None else "learned"


def agent_settings(
    env: str | Task, agent: str, overrides: dict[str, Any], *, learned_reward: bool = True
) -> tuple[str, dict[str, Any]]:
    """The task id of ``env`` and an agent's settings: the task's settings for ``agent``
    (:meth:`Task.settings_for`, e.g. ``"pets"``), then the ``overrides`` that are not ``None``.

    An env mbplan has no task for has no defaults, and is allowed only with
    ``reward="learned"`` among the overrides, for an agent that can learn its reward
    (``learned_reward``; the settings then carry ``reward``). An agent that cannot gets
    no ``reward`` setting, and an unknown env is refused.

    Raises:
        ValueError: an unknown id without a learned reward (the message says the ways out).
    """
    if learned_reward:
        overrides = {**overrides, "reward": resolve_reward(env, overrides.get("reward"))}
    task = find_task(env)
    if task is None and overrides.get("reward") != "learned":
        try:
            make_task(env)  # the unknown id's error, naming the known ones
        except ValueError as err:
            if not learned_reward:
                raise
            raise ValueError(f"{err}; or learn its reward and termination: --reward learned") from None
    env_id = task.env_id if task is not None else str(env)
    defaults = task.settings_for(agent) if task is not None else {}
    return env_id, {**defaults, **{k: v for k, v in overrides.items() if v is not None}}


def check_env_kwargs(env_id: str, env_kwargs: dict[str, Any]) -> None:
    """Refuse env settings the env's constructor cannot take, naming the setting.

    Read from the constructor Gymnasium registered for ``env_id``: a setting it has no
    parameter for (where it takes no ``**kwargs``), and a value whose kind differs from
    the parameter's default (a number, a flag, a text) are refused before any env or
    task is built. Ids Gymnasium does not know, and settings without a default, are
    left to the constructor.

    Raises:
        ValueError: naming the setting, the value and what the env wants.
    """
    if not env_kwargs or env_id not in gym.registry:
        return
    spec = gym.spec(env_id)
    try:
        creator = (
            spec.entry_point
            if callable(spec.entry_point)
            else gym.envs.registration.load_env_creator(str(spec.entry_point))
        )
        params = inspect.signature(creator).parameters
    except (ImportError, AttributeError, TypeError, ValueError):
        return  # an env whose constructor cannot be read: its own errors stand
    open_ended = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    named = {k: p for k, p in params.items() if p.kind is not inspect.Parameter.VAR_KEYWORD}
    takes = ", ".join(k for k, p in named.items() if p.default is not inspect.Parameter.empty)
    for key, value in env_kwargs.items():
        what = f"env setting {key}={value!r}: {env_id}"
        if key not in named:
            if open_ended:
                continue
            raise ValueError(f"{what} has no setting {key!r} (it has: {takes or 'none'})")
        default = named[key].default
        if default is inspect.Parameter.empty or default is None:
            continue
        if isinstance(default, bool):
            if not isinstance(value, bool):
                raise ValueError(f"{what}'s {key} is true or false (default {default})")
        elif isinstance(default, numbers.Real):
            if isinstance(value, bool) or not isinstance(value, numbers.Real):
                raise ValueError(f"{what}'s {key} is a number (default {default})")
        elif isinstance(default, str) and not isinstance(value, str):
            raise ValueError(f"{what}'s {key} is a text (default {default!r})")


def make_task(env: str | Task, **env_kwargs: Any) -> Task:
    """The task for a Gymnasium id (or a ``module:attr`` reference, or a task itself),
    with env settings shared by env and cost.

    Raises:
        ValueError: for an id mbplan has no task for.
    """
    if isinstance(env, Task):
        return env.with_env_kwargs(**env_kwargs) if env_kwargs else env
    if env not in TASKS:
        _load_entry_points()
    if env not in TASKS and ":" in env:
        task = load_reference(env)
        return task.with_env_kwargs(**env_kwargs) if env_kwargs else task
    try:
        held = TASKS[env]
    except KeyError:
        known = ", ".join(sorted(TASKS))
        raise ValueError(
            f"unknown env id {env!r}; mbplan knows: {known} (a task of your own: register it, "
            f"or pass module:attr)"
        ) from None
    check_env_kwargs(env, env_kwargs)
    if isinstance(held, Task):
        return held.with_env_kwargs(**env_kwargs) if env_kwargs else held
    return held(**env_kwargs)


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
    "ENTRY_POINT_GROUP",
    "agent_settings",
    "check_env_kwargs",
    "resolve_reward",
    "find_task",
    "FunctionTask",
    "load_reference",
    "make_task",
    "register",
]
