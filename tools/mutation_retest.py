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
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def survivors(session: Path) -> list[dict]:
    """The session's surviving mutations (operator, occurrence, module), in its order."""
    out = subprocess.run(["cosmic-ray", "dump", str(session)], capture_output=True, text=True, check=True)
    items = []
    for line in out.stdout.splitlines():
        item, result = json.loads(line)
        if result and result.get("test_outcome") == "survived":
            items.append(item["mutations"][0])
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
    sock = work / "forkserver.sock"  # torch imported once (tools/mutation_forkserver.py)
    server = subprocess.Popen([sys.executable, "tools/mutation_forkserver.py", "serve", str(sock)], cwd=work,
                              env=env)  # fmt: skip
    while not sock.exists():
        if server.poll() is not None:
            return 1
        time.sleep(0.2)
    try:
        return retest(session, tests, work)
    finally:
        server.kill()


def retest(session: Path, tests: str, work: Path) -> int:
    counts = {"annotation (equivalent)": 0, "killed now": 0, "still survives": 0}
    sock = str(work / "forkserver.sock")
    for mutation in survivors(session):
        path = work / mutation["module_path"]
        original = path.read_text()
        subprocess.run(["cosmic-ray", "apply", mutation["module_path"], mutation["operator_name"],
                        str(mutation["occurrence"])], cwd=work, check=True, capture_output=True)  # fmt: skip
        # the mutant as applied to today's file: the session's diff was taken on the file of
        # its day, and an occurrence lands elsewhere once lines of its kind are added or cut
        before, mutated = original.splitlines(), path.read_text().splitlines()
        diff = "\n".join(difflib.unified_diff(before, mutated, lineterm=""))
        if is_annotation(diff):
            path.write_text(original)
            counts["annotation (equivalent)"] += 1
            continue
        # in a fork of the server, with the flags every mutant's tests run with (MUTANT_ARGS)
        cmd = [sys.executable, "tools/mutation_forkserver.py", "run", sock, "300", "--", *tests.split()]
        result = subprocess.run(cmd, cwd=work, capture_output=True)
        path.write_text(original)
        killed = result.returncode != 0
        counts["killed now" if killed else "still survives"] += 1
        lines = diff.splitlines()
        pairs = enumerate(zip(before, mutated, strict=False))
        at = str(next((i + 1 for i, (a, b) in pairs if a != b), len(before)))
        new = [ln[1:].strip() for ln in lines if ln.startswith("+") and not ln.startswith("+++")]
        old = [ln[1:].strip() for ln in lines if ln.startswith("-") and not ln.startswith("---")]
        shown = new[0][:80] if new else f"(removed: {old[0][:60] if old else '?'})"
        print(f"{'killed  ' if killed else 'SURVIVES'} {mutation['operator_name']:45s} {at:>4s} {shown}")
    print(counts)
    return 0


if __name__ == "__main__":
    sys.exit(main())
