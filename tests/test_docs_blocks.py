"""Every code block of the README and the guides runs (``tests/test_docs.py`` says how);
the algorithm and benchmark pages' blocks are in ``test_docs_blocks_more.py``, so the two
halves can run on two workers."""

from __future__ import annotations

import pytest

from tests.test_docs import DOCS, DOCUMENTS, ROOT, run_blocks

MORE = (DOCS / "algorithms", DOCS / "benchmarks")
PAGES = [p for p in DOCUMENTS if not any(p.is_relative_to(d) for d in MORE)]


@pytest.mark.slow
@pytest.mark.parametrize("path", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_code_block_of_the_page_runs(path, tmp_path, monkeypatch):
    run_blocks(path, tmp_path, monkeypatch)
