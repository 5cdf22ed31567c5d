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


def test_a_session_since_a_commit_runs_the_changed_lines_mutants_only(tmp_path, monkeypatch):
    since = _tool("mutation_since")
    diff = "@@ -3,0 +4,2 @@\n+a\n+b\n@@ -9 +11 @@\n-x\n+y\n@@ -20,3 +22,0 @@\n"  # added, changed, deleted
    assert since.changed_lines(diff) == {4, 5, 11}
    git = ["git", "-c", "user.name=t", "-c", "user.email=t@t"]
    (tmp_path / "mod.py").write_text("def f(x):\n    return x + 1\n\n\ndef g(x):\n    return x * 2\n")
    (tmp_path / "cr.toml").write_text(
        '[cosmic-ray]\nmodule-path = "mod.py"\ntimeout = 10\nexcluded-modules = []\n'
        'test-command = "true"\n\n[cosmic-ray.distributor]\nname = "local"\n'
    )
    monkeypatch.chdir(tmp_path)
    for cmd in (["init", "-q"], ["add", "mod.py"], ["commit", "-q", "-m", "first"]):
        subprocess.run([*git, *cmd], cwd=tmp_path, check=True, capture_output=True)
    (tmp_path / "mod.py").write_text("def f(x):\n    return x + 1\n\n\ndef g(x):\n    return x * 3 - 1\n")
    db = _session(tmp_path, "s.sqlite")
    with use_db(db) as d:
        lines = {item.job_id: item.mutations[0].start_pos[0] for item in d.work_items}
    assert {2, 6} <= set(lines.values())  # mutants on both functions' lines, the unchanged one's too
    assert since.main(db, "HEAD") == 0
    with use_db(db) as d:
        left = {item.job_id for item in d.pending_work_items}
        skipped = {job for job, r in d.results if r.worker_outcome == WorkerOutcome.SKIPPED}
    assert left and left == {job for job, line in lines.items() if line == 6}
    assert skipped == set(lines) - left
    with pytest.raises(SystemExit, match="no-such-rev"):
        since.main(_session(tmp_path, "t.sqlite"), "no-such-rev")
