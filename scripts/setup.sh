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
    .venv/bin/python -m pip install --quiet -e '.[test,bench]'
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
# Debian's libLLVM for Mitsuba 3's LLVM variant (the render cross-check; its test skips without it). Dr.Jit 1.x
# needs LLVM >= 15, and its code generation needs a release that lowers fminimum/fmaximum on x86 (19 does, 15 not).
if ! ls /usr/lib/x86_64-linux-gnu/libLLVM-19.so* >/dev/null 2>&1; then
    { [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null && echo "setup: installing libllvm19" >&2 \
        && (apt-get install -y -qq libllvm19 || (apt-get update -qq && apt-get install -y -qq libllvm19)); } || true
fi
# The dashboard (web/): npm ci + npm run build into web/dist, which `paintlab serve` serves at /. Skipped at once
# when the lockfile and the sources are those of the last build; without Node.js the server says how to build it.
if command -v npm >/dev/null; then
    web_hash=$(cd web && find package.json package-lock.json openapi.json index.html tsconfig.json vite.config.ts src scripts -type f \
        -print0 | sort -z | xargs -0 sha256sum | sha256sum | cut -d' ' -f1)
    if [ ! -f web/dist/index.html ] || [ "$(cat web/dist/.paintlab-build 2>/dev/null)" != "$web_hash" ]; then
        lock_hash=$(sha256sum web/package-lock.json | cut -d' ' -f1)
        if [ "$(cat web/node_modules/.paintlab-lock 2>/dev/null)" != "$lock_hash" ]; then
            echo "setup: installing the dashboard's npm packages (web/node_modules)" >&2
            (cd web && npm ci --no-audit --no-fund --loglevel=error) && echo "$lock_hash" > web/node_modules/.paintlab-lock
        fi
        echo "setup: building the dashboard (web/dist)" >&2
        if ! build_log=$(cd web && npm run --silent build 2>&1); then
            echo "$build_log" >&2
            echo "setup: the dashboard's build failed (above); fix it, or run: npm --prefix web run build" >&2
            exit 1
        fi
        echo "$web_hash" > web/dist/.paintlab-build
    fi
else
    echo "setup: no Node.js/npm: the dashboard (web/) is not built; the API works, / says how to build it" >&2
fi
# Debian's Chromium for the dashboard's browser tests (Playwright drives it; it never downloads a browser).
if [ ! -x /usr/bin/chromium ]; then
    { [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null && echo "setup: installing chromium" >&2 \
        && (apt-get install -y -qq chromium || (apt-get update -qq && apt-get install -y -qq chromium)); } || true
fi
