#!/usr/bin/env bash
# Consecutive `paintlab demo` runs to a fitted material with both cores kept busy by two CPU
# burners (issue 10's "five consecutive runs"): one line per run with its exit status, its
# seconds from the start to the end, the load average and the fit's relative RMS.
#   bash bench/demo_loop.sh [RUNS=5] [OUTPUT_DIR=/tmp/paintlab-demo-loop]
# Run it from a checkout set up by scripts/setup.sh; each run takes 8-15 minutes on 2 cores.
set -uo pipefail
cd "$(dirname "$0")/.."
runs="${1:-5}"
out="${2:-/tmp/paintlab-demo-loop}"
mkdir -p "$out"
commit=$(git rev-parse --short HEAD 2>/dev/null || echo unknown)
python3 -c 'while True: pass' & burner1=$!
python3 -c 'while True: pass' & burner2=$!
trap 'kill $burner1 $burner2 2>/dev/null' EXIT
for n in $(seq 1 "$runs"); do
    dir="$out/run$n"
    rm -rf "$dir" && mkdir -p "$dir"
    load_start=$(cut -d' ' -f1 /proc/loadavg)
    start=$(date +%s)
    .venv/bin/paintlab demo --port $((8180 + n)) --data-dir "$dir/data" --exit-after > "$dir/out.log" 2>&1
    status=$?
    seconds=$(( $(date +%s) - start ))
    rms=$(grep -Eo 'relative RMS [0-9.]+%' "$dir/out.log" | tail -1)
    echo "run $n commit $commit exit=$status seconds=$seconds load_start=$load_start" \
         "load_end=$(cut -d' ' -f1 /proc/loadavg) ${rms:-no fitted model} (log: $dir/out.log)" | tee -a "$out/summary.txt"
done
