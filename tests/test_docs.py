"""The user docs show the tables the engine enforces: regenerate them when the models change."""

from pathlib import Path

import pytest

from protocol.docs import SECTIONS, render

DOC = (Path(__file__).parents[1] / "docs" / "PROTOCOL.md").read_text()


@pytest.mark.parametrize("name", sorted(SECTIONS))
def test_protocol_doc_table_is_current(name):
    assert render(name) in DOC, f"docs/PROTOCOL.md table '{name}' is stale: python -m protocol.docs"
