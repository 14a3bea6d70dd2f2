#!/usr/bin/env bash
# The test command: installs the project and its dev tools into .venv at the versions of
# requirements.lock (the tested environment), runs ruff, the format check and mypy, then the
# tests. `bash tests/run.sh` runs every tier (CI); `bash tests/run.sh --fast` only the fast one
# (no processes, no learning to a score). Further arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
tier=()
if [ "${1:-}" = "--fast" ]; then
    shift
    tier=(-m "not process and not learning")
fi
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q -c requirements.lock -e '.[dev]'
.venv/bin/ruff check .
.venv/bin/ruff format --check .
# mypy reads the package as it installs: marl_zenoh is common/, marl_zenoh.services is services/.
rm -rf .venv/mypy && mkdir -p .venv/mypy/marl_zenoh
for f in common/*; do ln -s "$PWD/$f" .venv/mypy/marl_zenoh/; done
ln -s "$PWD/services" .venv/mypy/marl_zenoh/services
.venv/bin/mypy
.venv/bin/python -m pytest -q "${tier[@]}" "$@"
