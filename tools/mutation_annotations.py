"""Mark a cosmic-ray session's mutants inside type annotations as skipped, before it runs.

    python tools/mutation_annotations.py runs/mutation/rollout.sqlite

Under ``from __future__ import annotations`` an annotation is a string that is never
evaluated, so a mutant of one (``Tensor | None`` -> ``Tensor / None``) is equivalent: no
test can kill it, and running the suite for it only costs time (a third of base.py's
mutants). A mutant is skipped when its start lies inside a parameter's, a return's or an
annotated assignment's annotation, found with :mod:`ast` on the file as it is now (run
this right after ``cosmic-ray init``). A module without the future import is left as it
is: there annotations are evaluated at definition time. Prints the count skipped.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

from cosmic_ray.work_db import use_db
from cosmic_ray.work_item import WorkerOutcome, WorkResult

Span = tuple[tuple[int, int], tuple[int, int]]


def annotation_spans(source: str) -> list[Span]:
    """``((line, col), (end_line, end_col))`` of every annotation: lines 1-based, columns 0-based."""
    tree = ast.parse(source)
    future = [a.name for n in tree.body if isinstance(n, ast.ImportFrom) and n.module == "__future__"
              for a in n.names]  # fmt: skip
    if "annotations" not in future:
        return []
    found: list[ast.expr] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.arg) and node.annotation is not None:
            found.append(node.annotation)
        elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.returns is not None:
            found.append(node.returns)
        elif isinstance(node, ast.AnnAssign):
            found.append(node.annotation)
    return [((a.lineno, a.col_offset), (a.end_lineno or a.lineno, a.end_col_offset or 0)) for a in found]


def inside(pos: tuple[int, int], spans: list[Span]) -> bool:
    """Whether ``pos`` (line, col) lies within one of ``spans``."""
    return any(start <= pos < end for start, end in spans)


def main(session: str) -> int:
    spans: dict[Path, list[Span]] = {}
    skipped = total = 0
    with use_db(session) as db:
        for item in db.work_items:
            total += 1
            for mutation in item.mutations:
                path = Path(mutation.module_path)
                if path not in spans:
                    spans[path] = annotation_spans(path.read_text())
                if inside(tuple(mutation.start_pos), spans[path]):
                    skip = WorkResult(worker_outcome=WorkerOutcome.SKIPPED, output=None, test_outcome=None)
                    db.set_result(item.job_id, skip)
                    skipped += 1
                    break
    print(f"{skipped} of {total} mutants are inside annotations: skipped (equivalent)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
