"""Tools from outside Python that some tests need: Node with the official JavaScript client
(tests/js) and Debian's Chromium. On a developer's machine without one, those tests are
skipped with the command that installs it; in CI (CI=true) a missing tool is an error at
collection, so a machine that lacks one fails instead of passing while it tests less."""

import os
import shutil
from pathlib import Path

import pytest

IN_CI = os.environ.get("CI") == "true"  # as CI sets it, and as scripts/setup.sh reads it

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
JS_CLIENT = Path(__file__).parent / "js" / "node_modules" / "socket.io-client"


def needs(found: bool, what: str, install: str) -> pytest.MarkDecorator:
    """A mark for the tests that need ``what``: a skip where it is missing, but in CI an
    error that says how to install it."""
    if not found and IN_CI:
        raise RuntimeError(f"CI=true, and {what} is missing: {install}. CI tests with it")
    return pytest.mark.skipif(not found, reason=f"needs {what} ({install})")


def needs_chromium() -> pytest.MarkDecorator:
    return needs(CHROMIUM is not None, "Debian's chromium", "apt-get install chromium")


def needs_js_client() -> pytest.MarkDecorator:
    found = shutil.which("node") is not None and JS_CLIENT.exists()
    return needs(found, "Node and tests/js's socket.io-client", "bash scripts/setup.sh")
