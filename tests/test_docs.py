"""The docs cannot rot: the site builds with warnings as errors, every code block runs, the
references cover every option and public name, and the README's figures are data rows.

The blocks run with Sybil: each Python block in a document's shared namespace, each bash
block in a shell, both in a scratch folder with the repository on the path (so
``examples.point_mass`` imports, as from the repository root). A block a test cannot
afford (a training run of minutes, an install) is preceded by ``<!-- skip: next "why" -->``
and must say why.
"""

from __future__ import annotations

import argparse
import csv
import importlib.util
import os
import re
import subprocess
import sys
import unittest
from pathlib import Path
from typing import Any

import pytest
import tomllib

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
DOCUMENTS = [ROOT / "README.md", *sorted(DOCS.rglob("*.md"))]

sybil = pytest.importorskip("sybil", reason="the docs extra (pip install -e '.[docs]') runs the docs' code")
from sybil import Sybil  # noqa: E402
from sybil.parsers.markdown import CodeBlockParser, PythonCodeBlockParser, SkipParser  # noqa: E402


def _hooks() -> Any:
    spec = importlib.util.spec_from_file_location("mbplan_docs_hooks", DOCS / "hooks.py")
    assert spec and spec.loader
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


hooks = _hooks()


def _shell(example: Any) -> None:
    """Run a bash block in the document's scratch folder; its output is the failure's message."""
    env = {**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    env.setdefault("MPLBACKEND", "Agg")
    done = subprocess.run(
        ["bash", "-euo", "pipefail", "-c", example.parsed],
        cwd=example.document.namespace["__scratch__"],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    if done.returncode != 0:
        tail = (done.stdout + done.stderr)[-2000:]
        raise AssertionError(f"exit status {done.returncode} of\n{example.parsed}\n{tail}")


SYBIL = Sybil(parsers=[PythonCodeBlockParser(), CodeBlockParser("bash", _shell), SkipParser()])
RUNNABLE = re.compile(r"^```(python|bash)\s*$", re.M)
SKIP = re.compile(r"^<!-- skip: next(.*?)-->\s*$", re.M)


def _blocks(path: Path) -> tuple[int, int]:
    """(blocks that run, blocks skipped) of one document."""
    text = path.read_text()
    skipped = len(SKIP.findall(text))
    return len(RUNNABLE.findall(text)) - skipped, skipped


def run_blocks(path: Path, tmp_path: Path, monkeypatch: Any) -> None:
    """Each Python and bash block of ``path`` runs (in order, as a reader would), unless
    marked skipped; the number that ran is the number the page holds."""
    import mbplan.tasks

    document = SYBIL.parse(path)
    document.namespace["__scratch__"] = tmp_path
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(ROOT))
    monkeypatch.setattr(mbplan.tasks, "TASKS", dict(mbplan.tasks.TASKS))  # ids a document registers
    monkeypatch.setenv("MPLBACKEND", "Agg")
    ran = 0
    for example in document:
        try:
            example.evaluate()
        except unittest.SkipTest:
            continue
        if example.region.evaluator is not None and not isinstance(example.parsed, tuple):
            ran += 1
    assert ran == _blocks(path)[0], f"{path.name}: ran {ran} blocks, expected {_blocks(path)[0]}"


def test_every_skipped_block_says_why_and_most_blocks_run():
    """A skip carries its reason; across the README and the docs, most code blocks run."""
    for path in DOCUMENTS:
        for reason in SKIP.findall(path.read_text()):
            assert re.fullmatch(r'\s*"[^"]{8,}"\s*', reason), (
                f"{path.name}: a skip without a reason: {reason!r}"
            )
    ran = sum(_blocks(p)[0] for p in DOCUMENTS)
    skipped = sum(_blocks(p)[1] for p in DOCUMENTS)
    assert ran >= 25 and ran > skipped, (ran, skipped)


@pytest.mark.slow
def test_the_site_builds_with_warnings_as_errors(tmp_path):
    """Broken links or cross-references, a page missing from the navigation, a public name
    without a docstring: each is a warning, and ``--strict`` fails the build on it."""
    done = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
        cwd=ROOT,
        env={**os.environ, "NO_MKDOCS_2_WARNING": "1"},
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert "WARNING" not in done.stderr, done.stderr[-3000:]
    site = tmp_path / "site"
    cli = (site / "reference" / "cli" / "index.html").read_text()
    assert "--num-envs" in cli and "--explore-optimism" in cli  # generated, not hand-copied
    api = (site / "reference" / "api" / "planners" / "index.html").read_text()
    assert "plan_batch" in api and "mppi_weights" in api
    bench = (site / "benchmarks" / "many-states" / "index.html").read_text()
    assert "MPPI_Batched" in bench and "batch-mppi-b32-zen3" in bench


def test_every_option_of_every_command_is_in_the_cli_reference():
    """The reference is made from the parser itself, so it holds what ``--help`` shows."""
    page = hooks.cli_reference()
    sections = dict(re.findall(r"^## `(mbplan[^`]*)`\n(.*?)(?=^## |\Z)", page, re.M | re.S))
    commands = hooks.cli_parsers()
    assert {c for c, _ in commands} >= {
        "mbplan plan", "mbplan demo", "mbplan lab", "mbplan eval", "mbplan sweep", "mbplan train pets",
        "mbplan train pilco", "mbplan train sac", "mbplan train mbpo", "mbplan train vmpc",
    }  # fmt: skip
    for command, parser in commands:
        helped = set(re.findall(r"(?<![\w-])(--?[a-zA-Z][\w-]*)", parser.format_help()))
        for action in parser._actions:
            if isinstance(action, argparse._HelpAction):
                continue
            for option in action.option_strings:
                assert f"`{option}`" in sections[command], (command, option)
                assert option in helped
    assert "`--num-envs`" in sections["mbplan plan"] and "`--value-fit`" in sections["mbplan train vmpc"]


def test_every_public_name_has_a_reference_entry_with_a_docstring():
    modules = set(hooks.API_MODULES)
    assert {"mbplan", "mbplan.models", "mbplan.agents", "mbplan.planners", "mbplan.tasks"} <= modules
    homes = set(hooks.api_homes().values())
    for module in hooks.API_MODULES:
        page = hooks.api_reference(module)
        slug = hooks.api_page_slug(module)
        assert (DOCS / "reference" / "api" / f"{slug}.md").read_text().count(
            f"<!-- mbplan:api {module} -->"
        ) == 1
        for name in hooks.public_names(module):
            path = f"{module}.{name}"
            assert f"::: {path}\n" in page or f"| `{path}` |" in page, path
            if path in homes:
                assert not hooks.undocumented(path), f"{path} has no docstring"
    assert "mbplan.planners.CEM" in homes and "mbplan.mpc.BatchMPC" in homes


def test_an_undocumented_public_name_is_a_build_warning(monkeypatch, caplog):
    monkeypatch.setattr(hooks, "undocumented", lambda path: path.endswith(".CEM"))
    with caplog.at_level("WARNING", logger="mkdocs.plugins.mbplan"):
        hooks.api_reference("mbplan.planners")
    assert "public name mbplan.planners.CEM has no docstring" in caplog.text


def test_the_readme_is_short_and_each_of_its_figures_is_a_data_row():
    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) <= 150
    lines = readme.split("## Results", 1)[1].split("\n## ", 1)[0].splitlines()
    rows = {r["id"]: r for r in hooks.figures()}
    named = 0
    for line in lines:
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        found = re.search(r"\[`([\w-]+)`\]\(docs/benchmarks/([\w-]+)\.md\)", line)
        if not found:
            continue
        row = rows[found.group(1)]  # a data row that exists
        assert row["figure"] in cells[1], (row["id"], row["figure"], cells[1])
        assert row["cpu"] in cells[3], (row["id"], row["cpu"])
        if row["peer_figure"]:
            assert row["peer_figure"] in cells[2] and row["ratio"] in cells[2], row["id"]
        page = (DOCS / "benchmarks" / f"{found.group(2)}.md").read_text()
        topics = re.findall(r"<!-- mbplan:figures ([\w-]+) -->", page)
        assert row["topic"] in topics or any(row["id"].startswith(t + "-") for t in topics), row["id"]
        named += 1
    assert 5 <= named <= 8


def test_each_figure_row_is_complete_and_quotes_the_record():
    """A figure row names its CPU, command, date and commit, and its source sentence is in
    the record (``BENCHMARKS.md``) as it was measured."""
    record = (ROOT / "BENCHMARKS.md").read_text()
    with (ROOT / "benchmarks" / "data" / "figures.csv").open(newline="") as f:
        reader = csv.DictReader(f)
        assert tuple(reader.fieldnames or ()) == hooks.FIGURE_FIELDS
        rows = list(reader)
    assert len({r["id"] for r in rows}) == len(rows)
    for r in rows:
        for field in ("what", "figure", "cpu", "cpu_kind", "threads", "command", "date", "commit"):
            assert r[field], (r["id"], field)
        assert r["source"] in record, r["id"]
        assert re.fullmatch(r"\d{4}-\d\d-\d\d", r["date"]) and re.fullmatch(r"[0-9a-f]{7,}", r["commit"])


def test_every_registered_agent_has_its_algorithm_page_naming_its_config():
    from mbplan.agents import agents

    nav = (ROOT / "mkdocs.yml").read_text()
    for name, agent in sorted(agents().items()):
        page = DOCS / "algorithms" / f"{name}.md"
        assert f"algorithms/{name}.md" in nav, name
        assert f"`mbplan.agents.{agent.config_class.__name__}`" in page.read_text(), name
        assert f"mbplan train {name}" in page.read_text(), name


def test_the_version_is_one():
    import mbplan

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert mbplan.__version__ == project["version"]
    assert f"## {project['version']}" in (DOCS / "changelog.md").read_text()
