"""Settings declared once: a config dataclass's fields carry their bounds and choices.

Every run's settings are a dataclass (``PETSConfig``, ``SACConfig``, ``MBPOConfig``,
``PILCOConfig``, ``PlanConfig``). A field declared with :func:`setting` states its
allowed values beside its default; :func:`check_settings`, called from each config's
``__post_init__``, refuses a bad value with one message that names the field, so the
Python API and the command line (whose options ``cli.py`` generates from the same
fields, their docs from the class's ``Attributes:`` section) refuse the same values in
the same words. A field declared without :func:`setting` is still type-checked
(an ``int`` field refuses ``2.5`` and ``True``, a ``float`` field refuses NaN).
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import math
import re
import types
import typing
from collections.abc import Callable, Mapping, Sequence
from dataclasses import MISSING, dataclass, field
from typing import Any

__all__ = [
    "SettingError",
    "Spec",
    "TaskSettings",
    "check_field",
    "claim_name",
    "check_settings",
    "declare_task_settings",
    "device_setting",
    "field_docs",
    "setting",
    "spec_of",
    "task_fields",
]


class SettingError(ValueError):
    """A setting's value is refused; the message names the setting and the rule."""


@dataclass(frozen=True)
class Spec:
    """What a setting allows, and how the command line shows it.

    Attributes:
        low: the smallest allowed value (or element, for tuples).
        high: the largest allowed value.
        low_open: ``low`` itself is refused (``> low``, not ``>= low``).
        choices: the allowed strings; a callable is asked at check time (a registry).
        flag: the command-line option's name when it is not ``--field-name``.
        cli: offered on the command line.
        metavar: names of a tuple's elements in the help.
        pattern: a regular expression a string must match whole, and ``pattern_doc``
            says it in words for the error message.
        task: a task may set it (:class:`TaskSettings`); the run's own settings (its
            env, seed, device, output) are not a task's to choose.
    """

    low: float | None = None
    high: float | None = None
    low_open: bool = False
    choices: Sequence[str] | Callable[[], Sequence[str]] | None = None
    flag: str | None = None
    cli: bool = True
    metavar: tuple[str, ...] | None = None
    pattern: str | None = None
    pattern_doc: str = ""
    task: bool = True

    def allowed(self) -> Sequence[str] | None:
        """The allowed strings now (a registry's current names), or None for any."""
        return self.choices() if callable(self.choices) else self.choices


_KEY = "mbplan"


def setting(
    default: Any = MISSING,
    *,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    choices: Sequence[str] | Callable[[], Sequence[str]] | None = None,
    flag: str | None = None,
    cli: bool = True,
    metavar: tuple[str, ...] | None = None,
    pattern: str | None = None,
    pattern_doc: str = "",
    task: bool = True,
) -> Any:
    """A dataclass field with its rules (see :class:`Spec`); ``default`` as in ``field``."""
    spec = Spec(low, high, low_open, choices, flag, cli, metavar, pattern, pattern_doc, task)
    if default is MISSING:
        return field(metadata={_KEY: spec})
    return field(default=default, metadata={_KEY: spec})


def spec_of(f: dataclasses.Field) -> Spec:
    """The :class:`Spec` of a field (an empty one for a plain field)."""
    spec = f.metadata.get(_KEY)
    return spec if isinstance(spec, Spec) else Spec()


def field_docs(cls: type) -> dict[str, str]:
    """The ``Attributes:`` entries of a class's (and its bases') Google-style docstrings."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        text = inspect.cleandoc(klass.__dict__.get("__doc__") or "")
        match = re.search(r"^Attributes:\n((?:[ \t]+.*\n?|\n)+)", text, re.M)
        if not match:
            continue
        name, lines = None, []
        for line in match.group(1).splitlines():
            entry = re.match(r"^ {4}(\w+):\s*(.*)$", line)
            if entry:
                if name:
                    docs[name] = " ".join(lines)
                name, lines = entry.group(1), [entry.group(2)]
            elif name and line.strip():
                lines.append(line.strip())
        if name:
            docs[name] = " ".join(lines)
    return {k: _plain(v) for k, v in docs.items()}


def _plain(text: str) -> str:
    """A docstring's reST markup as plain text: ``x`` as x, :class:`~a.b.C` as C, :func:`a.f` as a.f."""
    text = re.sub(r":\w+:`~[\w.]*?(\w+)`", r"\1", text)
    text = re.sub(r":\w+:`([^`]*)`", r"\1", text)
    return re.sub(r"``([^`]*)``", r"\1", text)


@functools.cache
def _resolved_types(cls: type) -> dict[str, Any]:
    """A class's evaluated annotations, once per class (every config built checks each field)."""
    return typing.get_type_hints(cls)


def field_type(cls: type, name: str) -> tuple[type, bool, bool]:
    """``(element type, optional, is_tuple)`` of a config field's annotation."""
    hint = _resolved_types(cls)[name]
    optional = False
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        optional = len(args) < len(typing.get_args(hint))
        hint = args[0]
        origin = typing.get_origin(hint)
    if origin is tuple:
        return typing.get_args(hint)[0], optional, True
    return hint, optional, False


def _describe(spec: Spec, kind: type) -> str:
    noun = "an integer" if kind is int else "a number"
    parts = []
    if spec.low is not None:
        parts.append(f"{'>' if spec.low_open else '>='} {spec.low:g}")
    if spec.high is not None:
        parts.append(f"<= {spec.high:g}")
    return f"{noun} {' and '.join(parts)}" if parts else noun


def _check_scalar(name: str, value: Any, kind: type, spec: Spec) -> None:
    if kind is bool:
        if not isinstance(value, bool):
            raise SettingError(f"{name} must be true or false, got {value!r}")
        return
    if kind is str:
        if not isinstance(value, str):
            raise SettingError(f"{name} must be a string, got {value!r}")
        if spec.pattern is not None and not re.fullmatch(spec.pattern, value):
            raise SettingError(f"{name} must be {spec.pattern_doc or spec.pattern}, got {value!r}")
        allowed = spec.allowed()
        if allowed is not None and value not in allowed:
            raise SettingError(f"{name} must be one of {', '.join(allowed)}; got {value!r}")
        return
    if kind not in (int, float):
        return
    number_ok = isinstance(value, int | float) and not isinstance(value, bool)
    if kind is int and not (number_ok and float(value).is_integer()):
        raise SettingError(f"{name} must be {_describe(spec, int)}, got {value!r}")
    if not number_ok or not math.isfinite(value):
        raise SettingError(f"{name} must be {_describe(spec, kind)}, got {value!r}")
    too_low = spec.low is not None and (value <= spec.low if spec.low_open else value < spec.low)
    too_high = spec.high is not None and value > spec.high
    if too_low or too_high:
        raise SettingError(f"{name} must be {_describe(spec, kind)}, got {value!r}")


def check_field(cls: type, f: dataclasses.Field, value: Any) -> Any:
    """``value`` of the field ``f`` of the config dataclass ``cls`` if its rules allow it.

    Returns the value as stored: an ``int`` field's integral float (``5.0``, from JSON)
    as ``int``, a tuple field's list as a tuple.

    Raises:
        SettingError: naming the field, the rule and the value.
    """
    kind, optional, is_tuple = field_type(cls, f.name)
    if value is None:
        if optional:
            return None
        raise SettingError(f"{f.name} must be set, got None")
    spec = spec_of(f)
    if is_tuple:
        if isinstance(value, str) or not isinstance(value, Sequence):
            raise SettingError(f"{f.name} must be a sequence of {kind.__name__}, got {value!r}")
        for v in value:
            _check_scalar(f.name, v, kind, spec)
        want = len(spec.metavar) if spec.metavar else None
        if want is not None and len(value) != want:
            names = ", ".join(spec.metavar or ())
            raise SettingError(f"{f.name} needs {want} values ({names}), got {value!r}")
        if not value:
            raise SettingError(f"{f.name} needs at least one value, got {value!r}")
        return tuple(int(v) if kind is int else v for v in value)
    _check_scalar(f.name, value, kind, spec)
    return int(value) if kind is int and not isinstance(value, int) else value


def check_settings(config: Any) -> None:
    """Refuse the first field of a config dataclass whose value breaks its rules.

    ``int`` fields given an integral float (``5.0``, from JSON) are stored as ``int``;
    tuple fields given a list are stored as a tuple.

    Raises:
        SettingError: naming the field, the rule and the value.
    """
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        checked = check_field(type(config), f, value)
        if checked is not value:
            object.__setattr__(config, f.name, checked)


def task_fields(cls: type) -> tuple[str, ...]:
    """The fields of the config dataclass ``cls`` a task may set (:attr:`Spec.task`)."""
    return tuple(f.name for f in dataclasses.fields(cls) if spec_of(f).task)


#: The config each name of :class:`TaskSettings` is typed against (:func:`declare_task_settings`).
SCHEMAS: dict[str, type] = {}
_PENDING: list[TaskSettings] = []


class TaskSettings(Mapping[str, Any]):
    """A task's settings for one agent (or ``mbplan plan``), typed against its config.

    ``TaskSettings("pets", horizon=20, hidden=200)`` says: for this task, PETS plans 20
    steps ahead with 200-unit members, unless the user says otherwise. Every name must
    be a field of the agent's config that a task may set (:func:`task_fields`), and
    every value must pass that field's rules; both are checked when the settings are
    made, or, made before the agent's config is declared (a task module imported before
    the agents), when it is. A user's flags win over them; they win over the config's
    own defaults.

    Args:
        agent: the agent's name in the registry (``"pets"``, ``"mbpo"``, ``"vmpc"``,
            ...), or ``"plan"`` for ``mbplan plan``'s planner settings.
        **values: the settings.

    Raises:
        SettingError: a name the config has not (or a task may not set), or a bad
            value; one line naming the agent, the setting and the rule.
    """

    def __init__(self, agent: str, /, **values: Any) -> None:
        if not isinstance(agent, str) or not agent:
            raise SettingError(f"TaskSettings takes an agent's name first, got {agent!r}")
        self.agent = agent
        self._values = dict(values)
        if agent in SCHEMAS:
            self.check()
        else:
            _PENDING.append(self)

    def check(self) -> None:
        """Check the names and values against the agent's config (declared by now).

        Raises:
            SettingError: as the class says.
        """
        cls = SCHEMAS[self.agent]
        fields = {f.name: f for f in dataclasses.fields(cls)}
        allowed = task_fields(cls)
        for name, value in self._values.items():
            if name not in allowed:
                why = "is the run's own, not a task's" if name in fields else "is not one of its settings"
                raise SettingError(
                    f"task settings for {self.agent}: {name!r} {why} ({cls.__name__}; a task may set: "
                    f"{', '.join(allowed)})"
                )
            try:
                self._values[name] = check_field(cls, fields[name], value)
            except SettingError as err:
                raise SettingError(f"task settings for {self.agent}: {err}") from None

    def __getitem__(self, name: str) -> Any:
        return self._values[name]

    def __iter__(self) -> typing.Iterator[str]:
        return iter(self._values)

    def __len__(self) -> int:
        return len(self._values)

    def __repr__(self) -> str:
        inner = ", ".join(f"{k}={v!r}" for k, v in self._values.items())
        return f"TaskSettings({self.agent!r}{', ' if inner else ''}{inner})"


def declare_task_settings(agent: str, cls: type) -> None:
    """Type :class:`TaskSettings` named ``agent`` against the config dataclass ``cls``,
    and check those made before.

    Raises:
        SettingError: settings made before that ``cls`` refuses.
    """
    SCHEMAS[agent] = cls
    waiting = [t for t in _PENDING if t.agent == agent]
    _PENDING[:] = [t for t in _PENDING if t.agent != agent]
    for settings in waiting:
        settings.check()


def device_setting(default: str = "cpu") -> Any:
    """A torch device field: ``cpu``, ``cuda`` or ``cuda:N`` (that it exists is the run's check)."""
    return setting(default, pattern=r"cpu|cuda(:\d+)?", pattern_doc="cpu, cuda or cuda:N", task=False)


def claim_name(table: dict[str, Any], name: str, entry: Any, *, noun: str, replace: bool = False) -> None:
    """Put ``entry`` into the registry ``table`` under ``name`` (tasks by id, agents by name).

    Raises:
        ValueError: another entry holds ``name`` and ``replace`` is off; the message names it.
    """
    held = table.get(name)
    if held is not None and held is not entry and not replace:
        cls = held if isinstance(held, type) else type(held)
        raise ValueError(
            f"{noun} {name!r} is already registered (by {cls.__module__}.{cls.__qualname__}); "
            f"pick another {noun.split()[-1]} or pass replace=True"
        )
    table[name] = entry
