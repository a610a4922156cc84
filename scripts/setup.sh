#!/usr/bin/env bash
# Set up paintlab in a virtual environment at .venv/ in the checkout (idempotent).
# Needs Python 3.11; everything else comes from the package registries.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3.11}
command -v "$PYTHON" >/dev/null 2>&1 || PYTHON=python3
if ! "$PYTHON" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))'; then
    echo "setup: Python 3.11 is required, found $("$PYTHON" --version 2>&1)" >&2
    exit 1
fi
if [ ! -x .venv/bin/python ]; then
    echo "setup: creating .venv" >&2
    "$PYTHON" -m venv .venv
fi
stamp=.venv/.paintlab-installed
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
    echo "setup: installing Python dependencies into .venv" >&2
    .venv/bin/python -m pip install --quiet --upgrade pip
    .venv/bin/python -m pip install --quiet -e '.[test]'
    touch "$stamp"
fi
# mbpoll (libmodbus's Modbus master) for the wire tests; they skip without it. Installed only as root with apt.
if ! command -v mbpoll >/dev/null; then
    { [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null && echo "setup: installing mbpoll" >&2 \
        && (apt-get install -y -qq mbpoll || (apt-get update -qq && apt-get install -y -qq mbpoll)); } || true
fi
# docker-compose, to validate docker-compose.yml in the tests (no engine is needed for `config`).
if ! docker compose version >/dev/null 2>&1 && ! command -v docker-compose >/dev/null; then
    { [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null && echo "setup: installing docker-compose" >&2 \
        && (apt-get install -y -qq docker-compose || (apt-get update -qq && apt-get install -y -qq docker-compose)); } \
        || true
fi
