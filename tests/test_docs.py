"""The user docs show the tables the engine enforces: regenerate them when the models change."""

from pathlib import Path

import pytest

from protocol.docs import SECTIONS, render
from protocol.hyperparameters import REBUILD_KEYS

DOC = (Path(__file__).parents[1] / "docs" / "PROTOCOL.md").read_text()


@pytest.mark.parametrize("name", sorted(SECTIONS))
def test_protocol_doc_table_is_current(name):
    assert render(name) in DOC, f"docs/PROTOCOL.md table '{name}' is stale: python -m protocol.docs"


def test_the_protocol_doc_names_every_key_that_rebuilds_a_brain() -> None:
    start = DOC.index("change what the") - 300
    passage = DOC[start : start + 400]
    missing = [key for key in REBUILD_KEYS if f"`{key}`" not in passage]
    assert not missing, f"docs/PROTOCOL.md's rebuild rule does not name {missing}"
