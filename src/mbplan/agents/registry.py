"""The agent registry: the one list of training agents every entry point reads.

``mbplan train NAME``, ``mbplan sweep -- train NAME ...``, ``mbplan eval RUN`` and
:func:`~mbplan.agents.load_trained` all find an agent here, by its name (the
:attr:`~mbplan.agents.loop.RunLoop.name` of a :class:`~mbplan.agents.loop.RunLoop`
subclass, whose :attr:`~mbplan.agents.loop.RunLoop.config_class` gives its settings).

mbplan's own agents are registered when :mod:`mbplan.agents` is imported. A package
adds its own through an entry point in the ``mbplan.agents`` group, as tasks are added
through ``mbplan.tasks``::

    # pyproject.toml of the package
    [project.entry-points."mbplan.agents"]
    hill = "my_package.hill:HillClimb"

or in Python with :func:`register_agent` (then only that process knows it).
"""

from __future__ import annotations

import dataclasses

from mbplan.agents.loop import RunLoop
from mbplan.settings import claim_name, declare_task_settings

ENTRY_POINT_GROUP = "mbplan.agents"
"""The entry-point group through which an installed package adds its agents."""
AGENTS: dict[str, type[RunLoop]] = {}
"""Every agent by name (read it through :func:`agents`, which adds the installed packages' ones)."""
_loaded_entry_points = False


def register_agent(agent: type[RunLoop], *, replace: bool = False) -> type[RunLoop]:
    """Make an agent class findable by its name from every entry point.

    Args:
        agent: a :class:`~mbplan.agents.loop.RunLoop` subclass with a ``name`` and a
            dataclass ``config_class``.
        replace: allow taking a name that another agent holds.

    Returns:
        ``agent``, so it can be used as a class decorator.

    Raises:
        ValueError: ``agent`` is not a RunLoop subclass, lacks a name or a config
            dataclass, or its name is taken.
    """
    if not (isinstance(agent, type) and issubclass(agent, RunLoop)):
        raise ValueError(f"register_agent takes a RunLoop subclass, got {agent!r}")
    name = getattr(agent, "name", None)
    if not isinstance(name, str) or not name or " " in name:
        raise ValueError(f"agent {agent.__qualname__} needs a name (one word), got {name!r}")
    config = getattr(agent, "config_class", None)
    if not (isinstance(config, type) and dataclasses.is_dataclass(config)):
        raise ValueError(f"agent {name!r} needs a dataclass config_class, got {config!r}")
    claim_name(AGENTS, name, agent, noun="agent name", replace=replace)
    declare_task_settings(name, config)  # a task's TaskSettings(name, ...) are typed against it
    return agent


def _load_entry_points() -> None:
    """Register the agents installed packages declare under ``mbplan.agents`` (once).

    A package whose agent does not load is named in one line; the others still load.
    """
    global _loaded_entry_points
    if _loaded_entry_points:
        return
    _loaded_entry_points = True
    import sys
    from importlib.metadata import entry_points

    for ep in entry_points(group=ENTRY_POINT_GROUP):
        if ep.name in AGENTS:
            continue
        try:
            register_agent(ep.load())
        except Exception as err:  # noqa: BLE001 - one broken package must not stop mbplan
            print(f"agent entry point {ep.name} = {ep.value}: not loaded ({err})", file=sys.stderr)


def agents() -> dict[str, type[RunLoop]]:
    """Every agent by name: mbplan's and the installed packages'."""
    _load_entry_points()
    return dict(AGENTS)


def agent_named(name: str) -> type[RunLoop]:
    """The agent registered as ``name``.

    Raises:
        ValueError: no agent has that name (the message names the known ones).
    """
    known = agents()
    if name not in known:
        raise ValueError(f"unknown agent {name!r}; mbplan knows: {', '.join(sorted(known))}")
    return known[name]


def agent_for_command(command: str | None) -> type[RunLoop] | None:
    """The agent whose runs ``command`` (``run.json``'s, e.g. ``"train pets"``) writes; None if none."""
    if command is None or not command.startswith("train "):
        return None
    return agents().get(command.removeprefix("train "))
