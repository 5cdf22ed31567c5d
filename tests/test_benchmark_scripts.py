"""Every script in ``benchmarks/`` imports against today's library.

The scripts are run by hand, not by the suite, so a renamed function they call would
break them silently; importing each one (as ``python benchmarks/NAME.py`` does, with
``benchmarks/`` on the path) catches that without running a benchmark.
"""

from __future__ import annotations

import importlib
import sys
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).parents[1] / "benchmarks"
SCRIPTS = sorted(p.stem for p in BENCHMARKS.glob("*.py"))


def test_the_scripts_are_found() -> None:
    assert len(SCRIPTS) >= 20 and "vmpc_play" in SCRIPTS


@pytest.mark.parametrize("name", SCRIPTS)
def test_the_script_imports(name, monkeypatch) -> None:
    monkeypatch.syspath_prepend(str(BENCHMARKS))
    monkeypatch.syspath_prepend(str(BENCHMARKS.parent))  # fault_soak reads the tests' driver
    module = importlib.import_module(name)
    assert callable(getattr(module, "main", None)), f"benchmarks/{name}.py has no main()"
    sys.modules.pop(name, None)
