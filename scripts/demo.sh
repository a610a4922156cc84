#!/usr/bin/env bash
# The main job: set up, then `paintlab demo` - the whole lab on embedded defaults (server and
# dashboard, local workers, the simulated dome) with one measurement end to end. Arguments go
# to `paintlab demo` (--port, --data-dir, --cameras, --no-measurement, --exit-after; `paintlab demo
# --help` lists them all); Ctrl-C stops it.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/paintlab demo "$@"
