#!/usr/bin/env bash
# For maintainers: resolve every dependency anew, write the locks that scripts/setup.sh and CI
# install from, then set up from them and run the whole suite.
#   bash scripts/refresh-lock.sh                          # newest releases within pyproject's ranges
#   bash scripts/refresh-lock.sh --upgrade-package ray    # one package only (uv's own flags)
# Python: requirements/lock.txt, by uv pip compile, with every file's hash, for every platform
# (--universal: Linux, macOS and Windows in one file). PyTorch is left out of it
# (requirements/excludes.txt) and installed by its exact version (scripts/setup.sh says why);
# what torch itself requires is in it (requirements/torch-deps.in).
# JavaScript: tests/js/package-lock.json, which `npm ci` installs as it is.
set -euo pipefail
cd "$(dirname "$0")/.."

UV_VERSION=0.13.15  # the resolver, pinned too: another version may resolve otherwise
PYTHON=${PYTHON:-python3}
if [ ! -x .venv-lock/bin/uv ]; then
  "$PYTHON" -m venv .venv-lock
  .venv-lock/bin/python -m pip install --quiet --disable-pip-version-check "uv==$UV_VERSION"
fi
uv_args=("$@")
[ ${#uv_args[@]} -gt 0 ] || uv_args=(--upgrade)
.venv-lock/bin/uv pip compile pyproject.toml requirements/torch-deps.in \
  --extra dev --excludes requirements/excludes.txt --universal --python-version 3.11 \
  --generate-hashes --custom-compile-command "bash scripts/refresh-lock.sh" --quiet \
  --output-file requirements/lock.txt "${uv_args[@]}"
(cd tests/js && npm update --package-lock-only --no-audit --no-fund --silent)

bash scripts/setup.sh
.venv/bin/python -m pytest
echo "the locks are refreshed and the suite passed: commit requirements/lock.txt and tests/js/package-lock.json"
