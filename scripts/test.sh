#!/usr/bin/env bash
# Set up (if needed) and run the whole test suite. Extra arguments go to pytest.
# The suite runs in PAINTLAB_TEST_PROCESSES processes (pytest-xdist, each test file whole in one
# of them; default 2, this machine's cores); 0 runs it in this one process.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
processes="${PAINTLAB_TEST_PROCESSES:-2}"
if [ "$processes" -gt 0 ]; then
    set -- -n "$processes" --dist loadfile "$@"
fi
exec .venv/bin/python -m pytest "$@"
