"""MkDocs hooks: the pages' generated parts, made from the code and the data at build time.

A page asks for a generated part with a marker on a line of its own:

- ``<!-- mbplan:cli -->``: the command-line reference, read from the parser ``mbplan``
  itself builds (whose options are generated from the settings dataclasses), so it
  cannot drift from ``--help``;
- ``<!-- mbplan:api MODULE -->``: the API reference of a public module, one entry per
  name it exports (``__all__``), rendered by mkdocstrings from the docstrings; a public
  name without a docstring is a build warning, so ``mkdocs build --strict`` fails on it;
- ``<!-- mbplan:figures TOPIC -->``: the benchmark figures of one topic (or whose id starts
  with ``TOPIC-``), a row each of ``benchmarks/data/figures.csv``;
- ``<!-- mbplan:table floors -->`` and ``<!-- mbplan:table batch -->``: the tables
  ``benchmarks/tables.py`` renders from ``floors.csv`` and ``batch_plan.csv``;
- ``<!-- mbplan:record -->``: ``BENCHMARKS.md``, the chronological record, as an appendix.

The tests import this module to check that every option and every public name has its
entry (``tests/test_docs.py``).
"""

from __future__ import annotations

import argparse
import csv
import importlib
import inspect
import logging
import re
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "benchmarks" / "data"
log = logging.getLogger("mkdocs.plugins.mbplan")

MARKER = re.compile(r"^<!-- mbplan:(\w+)(?: ([\w.-]+))? -->$", re.M)

# The public modules with a reference page each, in the order a name's home is chosen:
# a name exported by several (``mbplan.CEM`` is ``mbplan.planners.CEM``) is documented on
# the first page that exports it and linked from the others.
API_MODULES = (
    "mbplan.planners",
    "mbplan.rollout",
    "mbplan.mpc",
    "mbplan.models",
    "mbplan.tasks",
    "mbplan.agents",
    "mbplan.value",
    "mbplan.plan",
    "mbplan.sweep",
    "mbplan",
)
FIGURE_FIELDS = (
    "id", "topic", "what", "figure", "peer", "peer_figure", "ratio", "cpu", "cpu_kind", "threads",
    "command", "source", "date", "commit",
)  # fmt: skip


# ---- the command line ------------------------------------------------------------------


def cli_parsers() -> list[tuple[str, argparse.ArgumentParser]]:
    """Every ``mbplan`` command's parser, as ``(command, parser)``, in the order of the page."""
    from mbplan.cli import build_parser, sweep_parser

    out: list[tuple[str, argparse.ArgumentParser]] = []

    def walk(prefix: str, parser: argparse.ArgumentParser) -> None:
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        if not subs:
            out.append((prefix, parser))
            return
        for name, child in subs[0].choices.items():
            if f"{prefix} {name}" == "mbplan sweep":
                out.append(("mbplan sweep", sweep_parser()))
            else:
                walk(f"{prefix} {name}", child)

    walk("mbplan", build_parser())
    return out


def _cell(text: str) -> str:
    return " ".join(str(text).split()).replace("|", "\\|")


def _option_row(action: argparse.Action) -> str:
    if action.option_strings:
        names = ", ".join(f"`{s}`" for s in action.option_strings)
    else:
        names = f"`{action.metavar or action.dest}`"
    if action.choices is not None and not isinstance(action.choices, dict):
        value = " \\| ".join(f"`{c}`" for c in action.choices)
    elif action.nargs == 0:
        value = "switch"
    else:
        value = f"`{action.metavar or action.dest.upper()}`"
        if action.nargs in ("+", "*"):
            value += " …"
    help_text = (action.help or "").replace("%(default)s", str(action.default))
    if action.required:
        help_text += " (required)"
    return f"| {names} | {value} | {_cell(help_text)} |"


def cli_reference() -> str:
    """The command-line reference: a section per command, a row per option."""
    lines: list[str] = []
    for command, parser in cli_parsers():
        lines += [f"## `{command}`", ""]
        if parser.description and command != "mbplan":
            lines += [_cell(parser.description), ""]
        lines += ["```", parser.format_usage().strip(), "```", "", "| option | value | what it does |"]
        lines.append("|---|---|---|")
        for action in parser._actions:
            if isinstance(action, argparse._HelpAction) or action.help == argparse.SUPPRESS:
                continue
            lines.append(_option_row(action))
        if command == "mbplan sweep":
            lines += ["", "The command to sweep follows `--`: any `mbplan plan` or `mbplan train …` command."]
        lines.append("")
    return "\n".join(lines)


# ---- the API ---------------------------------------------------------------------------


def public_names(module_name: str) -> list[str]:
    """A module's public names: its ``__all__``, or the classes and functions it defines."""
    module = importlib.import_module(module_name)
    names = getattr(module, "__all__", None)
    if names is not None:
        return list(names)
    return [
        n
        for n, obj in vars(module).items()
        if not n.startswith("_")
        and (inspect.isclass(obj) or inspect.isfunction(obj))
        and getattr(obj, "__module__", None) == module_name
    ]


def api_homes() -> dict[int, str]:
    """Each public object's documented path, ``id(obj) -> "module.Name"`` (its first page)."""
    homes: dict[int, str] = {}
    for module_name in API_MODULES:
        module = importlib.import_module(module_name)
        for name in public_names(module_name):
            obj = getattr(module, name)
            if inspect.ismodule(obj):
                continue
            homes.setdefault(id(obj), f"{module_name}.{name}")
    return homes


def api_page_slug(module_name: str) -> str:
    return "index" if module_name == "mbplan" else module_name.split(".", 1)[1]


_GRIFFE: dict[str, Any] = {}


def _griffe_object(path: str) -> Any:
    import griffe

    if "mbplan" not in _GRIFFE:
        _GRIFFE["mbplan"] = griffe.load(
            "mbplan", search_paths=[str(ROOT / "src")], docstring_parser=griffe.Parser.google
        )
    obj = _GRIFFE["mbplan"][path.split(".", 1)[1]] if "." in path else _GRIFFE["mbplan"]
    while getattr(obj, "is_alias", False):
        obj = obj.final_target
    return obj


def undocumented(path: str) -> bool:
    """Whether the public name at ``path`` has no docstring of its own (as mkdocstrings sees it)."""
    obj = _griffe_object(path)
    return obj.docstring is None or not obj.docstring.value.strip()


def api_reference(module_name: str) -> str:
    """A module's reference page body: a mkdocstrings entry per name it is the home of,
    a link to the home of each name it re-exports."""
    module = importlib.import_module(module_name)
    homes = api_homes()
    entries: list[str] = []
    links: list[str] = []
    for name in public_names(module_name):
        obj = getattr(module, name)
        if inspect.ismodule(obj):
            links.append(f"| `{module_name}.{name}` | the module [`{obj.__name__}`][{obj.__name__}] |")
            continue
        path = f"{module_name}.{name}"
        home = homes[id(obj)]
        if home != path:
            links.append(f"| `{path}` | [`{home}`][{home}] |")
            continue
        if undocumented(path):
            log.warning("public name %s has no docstring", path)
        entries.append(f"::: {path}")
    out = [f"::: {module_name}", "    options:", "      members: false", "      show_root_heading: false", ""]
    if links:
        out += ["| name | documented as |", "|---|---|", *links, ""]
    out += [e + "\n" for e in entries]
    return "\n".join(out)


# ---- the benchmarks ----------------------------------------------------------------------


def figures(path: Path = DATA / "figures.csv") -> list[dict[str, str]]:
    """The headline figures, a dict per row of ``benchmarks/data/figures.csv``."""
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def figures_table(topic: str) -> str:
    """The figures of one topic (or whose id starts with ``topic-``) as a table, with their
    commands below it."""
    rows = [r for r in figures() if topic in ("all", r["topic"]) or r["id"].startswith(topic + "-")]
    if not rows:
        log.warning("no figures for topic %r in benchmarks/data/figures.csv", topic)
        return ""
    lines = ["| what | mbplan | peer, same run | ratio | CPU | recorded |", "|---|---:|---|---:|---|---|"]
    commands: list[str] = []
    for r in rows:
        if r["command"] not in commands:
            commands.append(r["command"])
        peer = f"{r['peer']}: {r['peer_figure']}" if r["peer_figure"] else r["peer"]
        cpu = f"{r['cpu']}, {r['cpu_kind']}, {r['threads']} thread{'s' if r['threads'] != '1' else ''}"
        recorded = f"{r['date']}, `{r['commit']}`, [command {commands.index(r['command']) + 1}](#cmd-{topic})"
        cells = [r["what"], f"**{r['figure']}**", peer, r["ratio"], cpu, recorded]
        lines.append("| " + " | ".join(_cell(c) for c in cells) + " |")
    lines += ["", f'<a id="cmd-{topic}"></a>Commands:', ""]
    lines += [f"{i}. `{c}`" for i, c in enumerate(commands, 1)]
    lines += [
        "",
        "Row ids in `benchmarks/data/figures.csv`: " + ", ".join(f"`{r['id']}`" for r in rows) + ".",
    ]
    return "\n".join(lines) + "\n"


def data_table(name: str) -> str:
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import tables
    finally:
        sys.path.pop(0)
    if name == "floors":
        return tables.floors_table(DATA / "floors.csv")
    if name == "batch":
        return tables.batch_table(DATA / "batch_plan.csv")
    log.warning("no data table named %r", name)
    return ""


LINK = re.compile(r"(!?)\[([^\]]*)\]\(([^)\s]+)\)")


def record() -> str:
    """``BENCHMARKS.md`` for the site: its title dropped, headings one level down, and links
    into ``docs/`` made relative to the page (other files of the repository named as code)."""
    text = (ROOT / "BENCHMARKS.md").read_text()
    text = text.split("\n", 1)[1]

    def link(m: re.Match[str]) -> str:
        bang, label, target = m.groups()
        if target.startswith("docs/"):
            return f"{bang}[{label}](../{target[len('docs/') :]})"
        if target.startswith(("http://", "https://", "#")):
            return m.group(0)
        return f"{label} (`{target}`)"

    text = LINK.sub(link, text)
    return re.sub(r"^(#+) ", r"\1# ", text, flags=re.M)


# ---- the hook ----------------------------------------------------------------------------


def expand(markdown: str) -> str:
    """The page's markers replaced by what they ask for."""

    def one(m: re.Match[str]) -> str:
        kind, arg = m.group(1), m.group(2)
        if kind == "cli":
            return cli_reference()
        if kind == "api" and arg:
            return api_reference(arg)
        if kind == "figures" and arg:
            return figures_table(arg)
        if kind == "table" and arg:
            return data_table(arg)
        if kind == "record":
            return record()
        log.warning("unknown marker %r", m.group(0))
        return m.group(0)

    return MARKER.sub(one, markdown)


def on_page_markdown(markdown: str, **_: Any) -> str:
    """MkDocs' hook: expand the page's markers."""
    return expand(markdown)


SPHINX_ROLE = re.compile(r":(?:meth|func|class|attr|data|mod|exc|obj):<code>~?([\w.]+)(\(\))?</code>")


def on_page_content(html: str, **_: Any) -> str:
    """MkDocs' hook: the docstrings' Sphinx roles (``:class:`~mbplan.x.Y```), which the code's
    docstrings use for its readers in an editor, shown as code: ``Y`` for a ``~`` path."""

    def one(m: re.Match[str]) -> str:
        name = m.group(1)
        shown = name.rsplit(".", 1)[-1] if m.group(0).find("<code>~") != -1 else name
        return f"<code>{shown}{m.group(2) or ''}</code>"

    return SPHINX_ROLE.sub(one, html)
