"""A trained agent from its run folder, read without changing the run.

``mbplan train ALGO --out DIR`` leaves a checkpoint in ``DIR``; :func:`load_trained`
rebuilds the agent that wrote it (the command from ``run.json``, the settings from
``config.json``) at its newest checkpoint, so a user can play, inspect or film the
trained controller::

    from mbplan.agents import load_trained

    agent = load_trained("runs/vmpc_hopper")
    action = agent.learner.act(obs, deterministic=True)

Loading a checkpoint to train on is a resume (``--resume``): it drops the rows of
``progress.csv`` after the checkpoint and the summary of a finished run. Here the load
is read-only, and nothing is written into the folder: the run stays as it was, finished
or still being written.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import gymnasium as gym

from mbplan.agents.loop import RunLoop
from mbplan.agents.registry import agent_for_command, agents
from mbplan.runs import RUN_FILE, RunDir, RunError
from mbplan.tasks import load_reference
from mbplan.tasks.base import Task

#: Settings a read-only load turns off: they would write into the run's folder.
_WRITERS = {"video": False, "tensorboard": False}


def trained_config(run: str | Path, config_cls: type[Any], **overrides: Any) -> Any:
    """The settings of the run in ``run`` (its ``config.json``), ``overrides`` applied.

    Raises:
        RunError: no ``config.json``, one that is not JSON, or one with settings this
            version of mbplan does not know (the message names them).
    """
    path = Path(run) / "config.json"
    try:
        saved = json.loads(path.read_text())
    except FileNotFoundError:
        raise RunError(f"{path}: missing; not a finished or started training run") from None
    except ValueError as err:
        raise RunError(f"{path}: not JSON ({err})") from None
    if not isinstance(saved, dict):
        raise RunError(f"{path}: not a settings object")
    fields = {f.name for f in dataclasses.fields(config_cls)}
    unknown = sorted(set(saved) - fields)
    if unknown:
        raise RunError(f"{path}: settings this mbplan does not know: {', '.join(unknown)}")
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in saved.items()}
    values.update({k: v for k, v in _WRITERS.items() if k in fields})
    values.update(overrides)
    try:
        return config_cls(**values)
    except (TypeError, ValueError) as err:
        raise RunError(f"{path}: {err}") from None


def _register_users_task(folder: Path) -> None:
    """Import the user's task a run was trained on with ``--env module:attr``: its
    ``config.json`` holds only the task's id, which a new process does not know yet.

    Raises:
        RunError: the module does not import here (the message says which and why).
    """
    try:
        argv = json.loads((folder / RUN_FILE).read_text()).get("argv", [])
    except (ValueError, AttributeError):
        return
    refs = [b for a, b in zip(argv, argv[1:], strict=False) if a == "--env"]
    refs += [a.partition("=")[2] for a in argv if a.startswith("--env=")]
    for ref in refs:
        if ":" in ref:
            try:
                load_reference(ref)
            except ValueError as err:
                raise RunError(f"{folder} was trained on a task of your own: {err}") from None


def load_trained(
    run: str | Path, *, device: str | None = None, task: Task | None = None, quiet: bool = True
) -> RunLoop:
    """The agent of the training run in ``run`` at its newest checkpoint, read-only.

    The agent is the registry's for the run's command (``run.json``), so a run of an
    agent a package added comes back as that package's class. Nothing is written into
    ``run``; calling ``train(resume=True)`` on the agent afterwards continues the run as
    ``--resume`` would.

    Args:
        run: the run folder (``--out`` of ``mbplan train ALGO``).
        device: where to put the networks (``"cpu"``, ``"cuda"``); the run's own by default.
        task: the task of a run on a user's own task. Without it, a run trained with
            ``--env module:attr`` imports that module again (from the working directory
            or the path, as the training command did).
        quiet: no progress lines.

    Raises:
        RunError: ``run`` is not an mbplan training run, holds no checkpoint, or holds
            none that is usable (the message names the file and why).
    """
    folder = RunDir(run)
    if not (folder.path / RUN_FILE).exists():
        raise RunError(f"{folder.path}: no {RUN_FILE}, so not an mbplan run")
    command = folder.owner()
    agent_cls = agent_for_command(command)
    if agent_cls is None:
        known = ", ".join(f"`mbplan train {name}`" for name in sorted(agents()))
        raise RunError(f"{folder.path} holds a `mbplan {command}` run, not a trained agent ({known})")
    config_cls = agent_cls.config_class
    overrides = {"device": device} if device is not None else {}
    config = trained_config(folder.path, config_cls, **overrides)
    kwargs: dict[str, Any] = {"quiet": quiet}
    if task is not None:
        kwargs["task"] = task
    else:
        _register_users_task(folder.path)
    try:
        agent = agent_cls(config, folder.path, **kwargs)
    except (ValueError, gym.error.Error) as err:  # e.g. a user's env not registered here
        raise RunError(f"{folder.path}: {err}") from None
    if not agent.load_checkpoint(read_only=True):
        raise RunError(f"{folder.path} holds no checkpoint yet")
    return agent
