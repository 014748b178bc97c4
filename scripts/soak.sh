#!/usr/bin/env bash
# Soak test: learner + 2 actors with actor kills, RSS tracked; writes runs/soak/report.{json,md} and rss.png.
# Arguments go to scripts/soak.py (--minutes, --kill-every, --config, ...; see --help).
set -euo pipefail
cd "$(dirname "$0")/.."
. .venv/bin/activate
export MPLBACKEND=Agg OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
exec python scripts/soak.py "$@"
