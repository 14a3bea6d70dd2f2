#!/usr/bin/env bash
# The whole test command: installs the project and its dev tools into .venv (once), then runs
# the linters, the type checker and the test suite. Extra arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q -e '.[dev]'
.venv/bin/ruff check .
.venv/bin/ruff format --check .
# mypy reads the package as it installs: marl_zenoh is common/, marl_zenoh.services is services/.
rm -rf .venv/mypy && mkdir -p .venv/mypy/marl_zenoh
for f in common/*; do ln -s "$PWD/$f" .venv/mypy/marl_zenoh/; done
ln -s "$PWD/services" .venv/mypy/marl_zenoh/services
.venv/bin/mypy
.venv/bin/python -m pytest -q "$@"
