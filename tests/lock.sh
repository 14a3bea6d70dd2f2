#!/usr/bin/env bash
# Rewrites requirements.lock: the whole environment that the tests and the recorded results
# ran on. Resolves the project's declared ranges anew in a throw-away venv (so it picks up the
# newest allowed releases), then freezes it. Run it, then `bash tests/run.sh`, and commit both
# the lock and any results that changed with it.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
"$PY" -m venv "$tmp/venv"
"$tmp/venv/bin/python" -m pip install -q -e '.[dev,bench]'
{
    echo "# The tested environment (bash tests/lock.sh writes it; tests/run.sh installs with it)."
    echo "# Python $("$tmp/venv/bin/python" -c 'import platform; print(platform.python_version())'), $(date -u +%Y-%m-%d)."
    # torch's local label (+cpu) names a wheel only some indexes have; the version alone
    # matches the CPU wheel where one is on disk and the registry's build elsewhere.
    "$tmp/venv/bin/python" -m pip freeze --exclude-editable | sed -E 's/^(torch==[^+]+)\+.*/\1/'
} > requirements.lock
echo "wrote requirements.lock ($(grep -vc '^#' requirements.lock) packages)"
