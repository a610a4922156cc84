#!/usr/bin/env bash
# Set up (if needed) and run the whole test suite. Extra arguments go to pytest.
# The suite runs in PAINTLAB_TEST_PROCESSES processes (default 2, one per core of the CI
# machine; 0 runs it in this one); each test file runs whole in one of them, so a
# module's fixtures are built once.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
processes="${PAINTLAB_TEST_PROCESSES:-2}"
if [ "$processes" -gt 0 ]; then
    set -- -n "$processes" --dist loadfile "$@"
fi
exec .venv/bin/python -m pytest "$@"
