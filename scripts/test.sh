#!/usr/bin/env bash
# Run the test suite (sets up .venv first). Extra arguments go to pytest.
# MAGNIFIED_SLOW=1 runs the long versions of the tests that have a short default (tests/processes.py: LONG).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
. .venv/bin/activate
export PYTHONHASHSEED=0 MPLBACKEND=Agg SDL_VIDEODRIVER=dummy OMP_NUM_THREADS=${OMP_NUM_THREADS:-2}
set +e
python -m pytest -q -p no:cacheprovider --timeout=900 --durations=15 "$@"
rc=$?
set -e
if [ "$rc" -eq 5 ]; then echo "pytest collected no tests"; fi
exit "$rc"
