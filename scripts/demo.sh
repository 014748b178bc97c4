#!/usr/bin/env bash
# One command: set up, make the default scenes and summarise them (grows into the full method).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
. .venv/bin/activate
export MPLBACKEND=Agg SDL_VIDEODRIVER=dummy
echo "== scenes"
python -m sim.make_scenes
python -m sim.scenes info 'data/synthetic/eval/*' | tail -n 5
