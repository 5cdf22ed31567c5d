"""The mutation-testing tools of ``tools/`` (docs/testing.md): a session's results carried
to a fresh session of the same file, and refused for another version of it."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("cosmic_ray")
from cosmic_ray.work_db import use_db  # noqa: E402
from cosmic_ray.work_item import TestOutcome as Outcome  # noqa: E402
from cosmic_ray.work_item import WorkerOutcome, WorkResult  # noqa: E402

TOOLS = Path(__file__).resolve().parents[1] / "tools"


def _tool(name: str):
    spec = importlib.util.spec_from_file_location(name, TOOLS / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _session(root: Path, name: str) -> str:
    db = str(root / name)
    subprocess.run([sys.executable, "-m", "cosmic_ray.cli", "init", "cr.toml", db], cwd=root, check=True,
                   capture_output=True)  # fmt: skip
    return db


def test_a_sessions_results_carry_to_a_fresh_session_of_the_same_file_only(tmp_path, monkeypatch):
    carry = _tool("mutation_carry")
    (tmp_path / "mod.py").write_text("def f(x):\n    return x + 1 if x > 0 else x - 2\n")
    (tmp_path / "cr.toml").write_text(
        '[cosmic-ray]\nmodule-path = "mod.py"\ntimeout = 10\nexcluded-modules = []\n'
        'test-command = "true"\n\n[cosmic-ray.distributor]\nname = "local"\n'
    )
    monkeypatch.chdir(tmp_path)
    first = _session(tmp_path, "first.sqlite")
    with use_db(first) as db:
        jobs = [item.job_id for item in db.work_items]
        assert len(jobs) > 6
        outcomes = {}
        for i, job in enumerate(jobs[:5]):  # five finished, the rest pending
            test = (Outcome.KILLED, Outcome.SURVIVED)[i % 2]
            outcomes[job] = test
            db.set_result(job, WorkResult(worker_outcome=WorkerOutcome.NORMAL, output=f"run {i}\nline two",
                                          test_outcome=test))  # fmt: skip
        spec = {item.job_id: item.mutations[0] for item in db.work_items}
    carried = str(tmp_path / "carried" / "mod.csv.gz")
    assert carry.export(first, carried) == 5

    second = _session(tmp_path, "second.sqlite")  # new job ids: matched by what names each mutant
    assert carry.load(second, carried) == 5
    assert carry.load(second, carried) == 0  # already there: not written twice
    with use_db(second) as db:
        got = dict(db.results)
        assert len(got) == 5 and len(list(db.pending_work_items)) == len(jobs) - 5
        by_spec = {}
        for item in db.work_items:
            m = item.mutations[0]
            by_spec[(m.operator_name, m.occurrence, tuple(m.start_pos))] = got.get(item.job_id)
    for job, test in outcomes.items():
        m = spec[job]
        result = by_spec[(m.operator_name, m.occurrence, tuple(m.start_pos))]
        assert result is not None and result.test_outcome == test and result.output.endswith("line two")

    # another version of the file has other mutants: refused, named, nothing written
    (tmp_path / "mod.py").write_text("def f(x):\n    return x + 3\n")
    third = _session(tmp_path, "third.sqlite")
    with pytest.raises(SystemExit, match="another version of mod.py"):
        carry.load(third, carried)
    with use_db(third) as db:
        assert len(list(db.results)) == 0
