"""Every code block of the algorithm and benchmark pages runs (``tests/test_docs.py`` says how)."""

from __future__ import annotations

import pytest

from tests.test_docs import DOCUMENTS, ROOT, run_blocks
from tests.test_docs_blocks import MORE

PAGES = [p for p in DOCUMENTS if any(p.is_relative_to(d) for d in MORE)]


@pytest.mark.slow
@pytest.mark.parametrize("path", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_code_block_of_the_page_runs(path, tmp_path, monkeypatch):
    run_blocks(path, tmp_path, monkeypatch)
