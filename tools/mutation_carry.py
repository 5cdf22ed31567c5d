"""Carry a cosmic-ray session's results to another machine: out of its database into a
small committed file, and back into a fresh session of the same module.

    python tools/mutation_carry.py export runs/mutation/gp.sqlite docs/mutation/gp.csv.gz SOURCE
    python tools/mutation_carry.py import runs/mutation/gp.sqlite docs/mutation/gp.csv.gz

A session's database lives in ``runs/`` (ignored, lost with the machine), and a long
module (``gp.py``: ~1 600 mutants of a 12-second test file) does not finish in one
session. ``export`` writes one row per finished mutant, keyed by what names it in any
session of the same file (operator, occurrence, start and end) and holding its outcome
and the last lines of its test output (a real kill names its failing test); the file's
SHA-256 is written beside, so an ``import`` into a session of a changed file is refused
(its mutants are other mutants). ``import`` writes those results into a database that
``cosmic-ray init`` has just made, leaving the rest pending; ``tools/mutation.sh`` does
so by itself when ``docs/mutation/NAME.csv.gz`` exists and the database does not, and
exports whenever it stops, with ``SOURCE`` its copy of the module as the session began
(``runs/mutation/NAME.source``; default: the current folder).
"""

from __future__ import annotations

import csv
import gzip
import hashlib
import io
import sys
from pathlib import Path
from typing import Any

from cosmic_ray.work_db import use_db
from cosmic_ray.work_item import TestOutcome, WorkerOutcome, WorkResult

FIELDS = ["module", "operator", "occurrence", "start", "end", "worker_outcome", "test_outcome", "output"]
TAIL_LINES = 6  # of a mutant's test output: pytest's summary and the failing test's name


def _key(module: str, operator: str, occurrence: int | str, start: str, end: str) -> str:
    return f"{module}|{operator}|{int(occurrence)}|{start}|{end}"


def _at(pos: tuple[int, int]) -> str:
    return f"{pos[0]}:{pos[1]}"


def _spec_key(m: Any) -> str:
    """The key of a cosmic-ray ``MutationSpec``: the same in every session of one file."""
    return _key(str(m.module_path), m.operator_name, m.occurrence, _at(m.start_pos), _at(m.end_pos))


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def export(db: str, out: str, source: str = ".") -> int:
    """Write the finished mutants of session ``db`` to ``out`` (gzip CSV); returns how many.

    Args:
        db: the session's database.
        out: the carried file to write.
        source: the folder whose copy of each module is the one the session mutates
            (its SHA-256 is written beside the results): the tree it began from.
    """
    rows: list[list[str]] = []
    modules: set[str] = set()
    with use_db(db) as work:
        results = dict(work.results)
        for item in work.work_items:
            if item.job_id not in results or len(item.mutations) != 1:
                continue
            m = item.mutations[0]
            r = results[item.job_id]
            modules.add(str(m.module_path))
            tail = "\n".join((r.output or "").strip().splitlines()[-TAIL_LINES:])
            test = r.test_outcome.value if r.test_outcome else ""
            rows.append([str(m.module_path), m.operator_name, str(m.occurrence), _at(m.start_pos),
                         _at(m.end_pos), r.worker_outcome.value, test, tail])  # fmt: skip
    text = io.StringIO()
    text.write("".join(f"# sha256 {name} {_sha(Path(source) / name)}\n" for name in sorted(modules)))
    writer = csv.writer(text)
    writer.writerow(FIELDS)
    writer.writerows(rows)
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    with gzip.open(out, "wt", encoding="utf-8") as f:
        f.write(text.getvalue())
    return len(rows)


def load(db: str, carried: str) -> int:
    """Write the results carried in ``carried`` into session ``db``; returns how many.

    Raises:
        SystemExit: when the carried file was made from another version of a module, or
            names a mutant the session does not have.
    """
    with gzip.open(carried, "rt", encoding="utf-8") as f:
        lines = f.read().splitlines()
    for line in (x for x in lines if x.startswith("# sha256 ")):
        _, _, name, sha = line.split(" ")
        if not Path(name).exists() or _sha(Path(name)) != sha:
            raise SystemExit(f"{carried} was made from another version of {name}: start a new session")
    reader = csv.DictReader(x for x in lines if not x.startswith("#"))
    with use_db(db) as work:
        jobs = {_spec_key(item.mutations[0]): item.job_id for item in work.work_items}
        done = dict(work.results)
        count = 0
        for row in reader:
            key = _key(row["module"], row["operator"], row["occurrence"], row["start"], row["end"])
            if key not in jobs:
                raise SystemExit(f"{carried}: the session has no mutant {key} (made with other operators?)")
            if jobs[key] in done:
                continue
            test = TestOutcome(row["test_outcome"]) if row["test_outcome"] else None
            worker = WorkerOutcome(row["worker_outcome"])
            result = WorkResult(worker_outcome=worker, output=row["output"] or None, test_outcome=test)
            work.set_result(jobs[key], result)
            count += 1
    return count


if __name__ == "__main__":
    if len(sys.argv) not in (4, 5) or sys.argv[1] not in ("export", "import"):
        sys.exit("usage: python tools/mutation_carry.py export|import SESSION.sqlite CARRIED.csv.gz [SOURCE]")
    verb, session, carried_file = sys.argv[1:4]
    if verb == "export":
        n = export(session, carried_file, *sys.argv[4:])
        print(f"{carried_file}: {n} finished mutants of {session}")
    else:
        print(f"{session}: {load(session, carried_file)} results carried in from {carried_file}")
