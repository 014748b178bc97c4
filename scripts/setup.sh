#!/usr/bin/env bash
# Create or refresh .venv and install the project with its test and HF extras.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  echo "[setup] creating .venv"
  "$PY" -m venv .venv
fi
. .venv/bin/activate
stamp=.venv/.magnified-setup
want="$(cat pyproject.toml scripts/setup.sh | sha256sum | cut -d' ' -f1)"
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
  echo "[setup] .venv is up to date"
  exit 0
fi
# pip's notes about absent local mirrors are noise here; real errors still fail the script.
pip_q() { python -m pip "$@" 2>&1 | { grep -v "is ignored: it is neither" || true; }; return "${PIPESTATUS[0]}"; }
pip_q install --quiet --upgrade pip
# On a machine without CUDA, pin the CPU build of torch before the project, so the
# project's looser torch range does not pull a multi-GB CUDA build.
if ! command -v nvidia-smi >/dev/null 2>&1; then
  echo "[setup] no GPU found: installing torch==2.13.0 (CPU build)"
  pip_q install --quiet "torch==2.13.0"
fi
echo "[setup] installing the project"
pip_q install --quiet -e ".[test,hf]"
echo "$want" > "$stamp"
echo "[setup] done"
