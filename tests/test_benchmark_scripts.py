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


def test_floor_rows_are_tabled_per_cpu(tmp_path, monkeypatch) -> None:
    monkeypatch.syspath_prepend(str(BENCHMARKS))
    records, tables = importlib.import_module("records"), importlib.import_module("tables")
    path = tmp_path / "floors.csv"
    monkeypatch.setattr(sys, "argv", ["benchmarks/x.py", "--record", str(path)])
    records.append_rows(path, [dict(what="step A", ms="2.0", floor_ms="1.0", ratio="2.00")], dtype="float32")
    monkeypatch.setattr(
        records, "cpu_description",
        lambda: dict(cpu="Other CPU", cpu_family_model="9/9", cpu_kind="AMX", threads="2"),
    )  # fmt: skip
    records.append_rows(path, [dict(what="step B", ms="1.0", floor_ms="0.9", ratio="1.11")], dtype="bfloat16")
    text = tables.floors_table(path)
    assert text.count("| what | figure |") == 2  # one table per CPU
    assert "**Other CPU, family/model 9/9 (AMX), 2 threads**" in text
    a, b = text.index("step A"), text.index("step B")
    assert a < text.index("**Other CPU") < b
    assert "\n1. `python benchmarks/x.py --record" in text and "\n2. " not in text  # one command, once
    assert records.steal_pct((10, 1000), (15, 1100)) == 5.0
    for name in ("records", "tables"):
        sys.modules.pop(name, None)


def test_the_batch_planning_table_is_made_from_the_recorded_rows(monkeypatch) -> None:
    monkeypatch.syspath_prepend(str(BENCHMARKS))
    tables = importlib.import_module("tables")
    data = BENCHMARKS / "data" / "batch_plan.csv"
    text = tables.batch_table(data)
    lines = data.read_text().splitlines()
    assert "| B = 1 | B = 8 | B = 32 | B = 128 |" in text and "| pytorch_mppi MPPI_Batched |" in text
    first = lines[1].split(",")  # the first row's ms per plan is in the table as recorded
    assert f"| {first[0]} | {float(first[4]):.2f} (" in text
    sys.modules.pop("tables", None)
