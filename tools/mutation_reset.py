"""Put back to pending the kills of a cosmic-ray session that carry no test output.

    python tools/mutation_reset.py runs/mutation/rollout.sqlite

A mutant is killed when its test command exits nonzero. A real kill prints pytest's
report of the failing test; a kill with no output at all is a test command that never
ran its tests (before 2026-12-18 a fork server that had died made every later ``run``
fail to connect, and each such mutant was recorded as killed). This deletes those
results, so that ``tools/mutation.sh`` on the same module runs them again; prints how
many. A mutant that really hangs silently is put back too and is killed again on the rerun.
"""

from __future__ import annotations

import sqlite3
import sys


def reset(db: str) -> int:
    """Delete the silent kills' results in ``db``; returns how many."""
    with sqlite3.connect(db) as con:
        silent = "upper(test_outcome) = 'KILLED' AND trim(coalesce(output, '')) = ''"
        cur = con.execute(f"DELETE FROM work_results WHERE {silent}")
        return cur.rowcount


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__.strip().splitlines()[2].strip())
    print(f"{sys.argv[1]}: {reset(sys.argv[1])} silent kills put back to pending")
