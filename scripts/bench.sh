#!/usr/bin/env bash
# Rerun every benchmark; each prints its figure against a same-run baseline, last line JSON.
# The JSON lines are collected in runs/bench/summary.jsonl; copy the figures into benchmarks/RESULTS.md.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
. .venv/bin/activate
export MPLBACKEND=Agg SDL_VIDEODRIVER=dummy OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
mkdir -p runs/bench
: > runs/bench/summary.jsonl
for script in benchmarks/*.py; do
  name=$(basename "$script" .py)
  echo "== $script"
  python "$script" "$@" | tee "runs/bench/$name.log"
  tail -n 1 "runs/bench/$name.log" >> runs/bench/summary.jsonl
done
echo "wrote runs/bench/summary.jsonl"
