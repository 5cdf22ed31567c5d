"""Retest the surviving mutants of a cosmic-ray session against today's tests.

    python tools/mutation_retest.py runs/mutation/mpc.sqlite "tests/test_mpc.py"

In a scratch copy of the tree, each survivor is applied (``cosmic-ray apply``), the
tests are run, and the file is put back. The mutant shown (and judged) is the one applied
to today's file: a session names a mutant by operator and occurrence, so once the module
has changed an occurrence may fall on another line than the session's diff shows (run
the session again to count today's file afresh). Mutants of type annotations are not run: under
``from __future__ import annotations`` an annotation is a string that is never
evaluated, so no test can tell them apart (equivalent mutants). Prints a line per
survivor and the counts.
"""

from __future__ import annotations

import difflib
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def survivors(session: Path) -> list[tuple[dict, str]]:
    out = subprocess.run(["cosmic-ray", "dump", str(session)], capture_output=True, text=True, check=True)
    items = []
    for line in out.stdout.splitlines():
        item, result = json.loads(line)
        if result and result.get("test_outcome") == "survived":
            items.append((item["mutations"][0], result.get("diff", "")))
    return items


def is_annotation(diff: str) -> bool:
    """A mutant inside a type annotation (a parameter's, a return's or a field's): the
    line is the same once the annotations are cut out of it."""
    minus = [ln[1:].strip() for ln in diff.splitlines() if ln.startswith("-") and not ln.startswith("---")]
    plus = [ln[1:].strip() for ln in diff.splitlines() if ln.startswith("+") and not ln.startswith("+++")]
    if not minus or not plus or minus[0] == plus[0]:
        return False

    def cut(s: str) -> str:
        s = re.sub(r"->[^:]*:", "->:", s)
        return re.sub(r"(\w+): [^=,)]*", r"\1:", s)

    return cut(minus[0]) == cut(plus[0])


def main() -> int:
    session, tests = Path(sys.argv[1]).resolve(), sys.argv[2]
    work = Path("/tmp/mbplan-mutation-retest")
    shutil.rmtree(work, ignore_errors=True)
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT, capture_output=True,
                           text=True, check=True).stdout.split()  # fmt: skip
    for f in files:
        (work / f).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / f, work / f)
    env = {**os.environ, "PYTHONPATH": f"{work / 'src'}:{work}", "OMP_NUM_THREADS": "1"}
    counts = {"annotation (equivalent)": 0, "killed now": 0, "still survives": 0}
    for mutation, _ in survivors(session):
        path = work / mutation["module_path"]
        original = path.read_text()
        subprocess.run(["cosmic-ray", "apply", mutation["module_path"], mutation["operator_name"],
                        str(mutation["occurrence"])], cwd=work, check=True, capture_output=True)  # fmt: skip
        # the mutant as applied to today's file: the session's diff was taken on the file of
        # its day, and an occurrence lands elsewhere once lines of its kind are added or cut
        mutated = path.read_text().splitlines()
        diff = "\n".join(difflib.unified_diff(original.splitlines(), mutated, lineterm=""))
        if is_annotation(diff):
            path.write_text(original)
            counts["annotation (equivalent)"] += 1
            continue
        # -n 0: one process, no xdist workers to start for each mutant
        cmd = [sys.executable, "-m", "pytest", "-x", "-q", "-n", "0", "-p", "no:cacheprovider",
               *tests.split()]  # fmt: skip
        result = subprocess.run(cmd, cwd=work, env=env, capture_output=True, timeout=300)
        path.write_text(original)
        killed = result.returncode != 0
        counts["killed now" if killed else "still survives"] += 1
        lines = diff.splitlines()
        at = next((ln for ln in lines if ln.startswith("@@")), "@@ ? @@").split()[1].lstrip("-").split(",")[0]
        new = [ln[1:].strip() for ln in lines if ln.startswith("+") and not ln.startswith("+++")]
        old = [ln[1:].strip() for ln in lines if ln.startswith("-") and not ln.startswith("---")]
        shown = new[0][:80] if new else f"(removed: {old[0][:60] if old else '?'})"
        print(f"{'killed  ' if killed else 'SURVIVES'} {mutation['operator_name']:45s} {at:>4s} {shown}")
    print(counts)
    return 0


if __name__ == "__main__":
    sys.exit(main())
