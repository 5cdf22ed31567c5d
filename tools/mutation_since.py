"""Mark a cosmic-ray session's mutants outside the lines changed since a commit as skipped.

    python tools/mutation_since.py runs/mutation/training.sqlite 7893f8e

After a module's full run, a change to a few of its lines needs only their mutants run
again: the rest mutate code the earlier run's tests already killed, and the tests have
only grown since. A mutant is kept (left pending) when its first line is one the module
added or changed since ``REV`` (``git diff -U0 REV -- MODULE``, the new file's line
numbers); every other is marked skipped, so the session's report counts the change's
mutants alone. ``tools/mutation.sh`` runs this when ``SINCE=REV`` is set, right after
``cosmic-ray init`` (and after the annotations' skips). Prints the counts.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

from cosmic_ray.work_db import use_db
from cosmic_ray.work_item import WorkerOutcome, WorkResult

HUNK = re.compile(r"^@@ -\d+(?:,\d+)? \+(\d+)(?:,(\d+))? @@", re.M)


def changed_lines(diff: str) -> set[int]:
    """The new file's line numbers (1-based) that a ``git diff -U0`` adds or changes."""
    lines: set[int] = set()
    for m in HUNK.finditer(diff):
        start, count = int(m.group(1)), int(m.group(2) or 1)
        lines.update(range(start, start + count))  # count 0: a pure deletion adds no line
    return lines


def git_changed_lines(module: Path, rev: str) -> set[int]:
    """:func:`changed_lines` of ``module`` since ``rev``, read from git in its directory.

    Raises:
        SystemExit: ``rev`` is not a commit git knows (named in the message).
    """
    root = module.resolve().parent
    run = subprocess.run(
        ["git", "diff", "-U0", "--no-color", rev, "--", module.resolve().name],
        cwd=root, capture_output=True, text=True,
    )  # fmt: skip
    if run.returncode != 0:
        raise SystemExit(f"git diff {rev} of {module}: {run.stderr.strip().splitlines()[-1:]}")
    return changed_lines(run.stdout)


def main(session: str, rev: str, repo_module: str | None = None) -> int:
    """Skip the mutants of ``session`` outside the lines changed since ``rev``.

    Args:
        session: the cosmic-ray session database.
        rev: the commit the change is measured from.
        repo_module: where the module lies in a git work tree, when the session's
            ``module_path`` is a copy outside it (``tools/mutation.sh`` runs in one).
    """
    lines: dict[Path, set[int]] = {}
    kept = skipped = 0
    with use_db(session) as db:
        pending = {item.job_id for item in db.pending_work_items}
        for item in db.work_items:
            if item.job_id not in pending:  # already skipped (an annotation) or run
                continue
            mutation = item.mutations[0]
            path = Path(repo_module or mutation.module_path)
            if path not in lines:
                lines[path] = git_changed_lines(path, rev)
            if mutation.start_pos[0] in lines[path]:
                kept += 1
                continue
            skip = WorkResult(worker_outcome=WorkerOutcome.SKIPPED, output=None, test_outcome=None)
            db.set_result(item.job_id, skip)
            skipped += 1
    print(f"{kept} mutants on the lines changed since {rev} left to run; {skipped} others skipped")
    return 0


if __name__ == "__main__":
    if len(sys.argv) not in (3, 4):
        sys.exit("usage: python tools/mutation_since.py SESSION REV [MODULE_IN_REPO]")
    sys.exit(main(*sys.argv[1:]))
