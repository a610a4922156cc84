#!/usr/bin/env bash
# The main job until `paintlab demo` exists: render a virtual silver metallic paint as
# the dome would measure it, fit the car-paint model to it and print the report.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
mkdir -p out
.venv/bin/paintlab synth silver-metallic -o out/silver-metallic --cameras 60 --noise 0.02 --seed 1 --force
.venv/bin/paintlab fit out/silver-metallic -o out/silver-metallic-fit.json
