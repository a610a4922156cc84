#!/usr/bin/env bash
# Set up (if needed) and run the whole test suite. Extra arguments go to pytest.
# PAINTLAB_TEST_PROCESSES=N runs the suite in N processes (pytest-xdist; each test file whole
# in one of them). The default is 0, this one process: in two, a file of the rig's asyncio tests
# that ran after the browser tests in the same process failed (Playwright's session keeps an
# event loop running), and two processes on the 2-core CI machine took 39 minutes, not much
# less than one.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
processes="${PAINTLAB_TEST_PROCESSES:-0}"
if [ "$processes" -gt 0 ]; then
    set -- -n "$processes" --dist loadfile "$@"
fi
exec .venv/bin/python -m pytest "$@"
