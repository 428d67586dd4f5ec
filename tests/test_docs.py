"""The user docs show the tables the engine enforces: regenerate them when the models change."""

from pathlib import Path

import pytest

from protocol.docs import SECTIONS, render

DOC = (Path(__file__).parents[1] / "docs" / "PROTOCOL.md").read_text()


@pytest.mark.parametrize("name", sorted(SECTIONS))
def test_protocol_doc_table_is_current(name):
    assert render(name) in DOC, f"docs/PROTOCOL.md table '{name}' is stale: python -m protocol.docs"


def test_the_protocol_doc_names_every_key_that_rebuilds_a_brain() -> None:
    from server.brain import _REBUILT_BY

    start = DOC.index("change the network itself") - 200
    passage = DOC[start : start + 400]
    missing = [key for key in _REBUILT_BY if f"`{key}`" not in passage]
    assert not missing, f"docs/PROTOCOL.md's rebuild rule does not name {missing}"
