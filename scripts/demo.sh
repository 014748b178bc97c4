#!/usr/bin/env bash
# The whole method on the embedded default, in one command:
# scenes -> SFT -> RLFT (learner + 2 actors over Zenoh) -> open/closed-loop eval -> runs/demo/report.md
# Extra arguments are passed to every python command as config overrides, e.g. --set rl.steps=50.
set -euo pipefail
cd "$(dirname "$0")/.."
start=$(date +%s)
bash scripts/setup.sh
. .venv/bin/activate
export MPLBACKEND=Agg SDL_VIDEODRIVER=dummy
DEMO=runs/demo
mkdir -p "$DEMO"
say() { printf '\n== [%s, %ds] %s\n' "$(date +%H:%M:%S)" "$(( $(date +%s) - start ))" "$*"; }

say "1/5 scenes (data/synthetic/train and eval)"
if [ -f data/synthetic/.done ]; then
  echo "data/synthetic exists: reusing it (delete data/synthetic to regenerate)"
else
  python -m sim.make_scenes "$@"
  touch data/synthetic/.done
fi
python -m sim.scenes info 'data/synthetic/eval/*' | tail -n 3

say "2/5 SFT -> $DEMO/sft"
resume=(); ls -d "$DEMO"/sft/checkpoints/step_* >/dev/null 2>&1 && resume=(--resume)
python -m learner --stage sft --out "$DEMO/sft" "${resume[@]}" "$@"

say "3/5 RLFT: python -m learner + python -m actors --n 2 -> $DEMO/rlft"
SFT_CKPT=$(ls -d "$DEMO"/sft/checkpoints/step_* | sort | tail -n 1)
resume=(); ls -d "$DEMO"/rlft/checkpoints/step_* >/dev/null 2>&1 && resume=(--resume)
python -m learner --stage rlft --init "$SFT_CKPT" --out "$DEMO/rlft" "${resume[@]}" "$@" &
learner_pid=$!
trap 'kill $learner_pid 2>/dev/null || true; kill $actors_pid 2>/dev/null || true' EXIT
python -m actors --n 2 "$@" 2> >(grep --line-buffered -E "joined|stop|rollouts \(" >&2) &
actors_pid=$!
wait $learner_pid
wait $actors_pid || true
trap - EXIT
RLFT_CKPT=$(ls -d "$DEMO"/rlft/checkpoints/step_* | sort | tail -n 1)
python -m magnified.io.archive info "$DEMO/rlft/rollouts" | head -n 12

say "4/5 evaluation, open and closed loop, on data/synthetic/eval"
for policy in constant_velocity sft rlft; do
  case $policy in
    sft) spec=$SFT_CKPT ;;
    rlft) spec=$RLFT_CKPT ;;
    *) spec=$policy ;;
  esac
  echo "-- $policy ($spec)"
  # two single-threaded simulation workers fill the 2 cores (constant velocity needs no model)
  workers=2; [ "$policy" = constant_velocity ] && workers=1
  OMP_NUM_THREADS=1 python -m sim.closed_loop_eval --policy "$spec" --scenes 'data/synthetic/eval/*' \
    --out "$DEMO/eval/$policy" --replan-every 10 --video 1 --workers "$workers" "$@" | tail -n 4
done

say "5/5 report"
python -m experiments.report "$DEMO" --elapsed-s $(( $(date +%s) - start ))
