"""The tests that need Node or Chromium skip where one is missing, but fail CI (CI=true)."""

import needs
import pytest


def test_a_missing_tool_skips_its_tests_on_a_developers_machine(monkeypatch) -> None:
    monkeypatch.setattr(needs, "IN_CI", False)
    mark = needs.needs(False, "Debian's chromium", "apt-get install chromium")
    assert mark.name == "skipif" and mark.args == (True,)
    assert mark.kwargs["reason"] == "needs Debian's chromium (apt-get install chromium)"


def test_a_missing_tool_is_an_error_in_ci(monkeypatch) -> None:
    monkeypatch.setattr(needs, "IN_CI", True)
    with pytest.raises(RuntimeError, match="CI=true, and Node is missing: bash scripts/setup.sh"):
        needs.needs(False, "Node", "bash scripts/setup.sh")


def test_a_tool_that_is_there_runs_its_tests_in_ci_too(monkeypatch) -> None:
    monkeypatch.setattr(needs, "IN_CI", True)
    assert needs.needs(True, "Node", "bash scripts/setup.sh").args == (False,)
