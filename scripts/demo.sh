#!/usr/bin/env bash
# The whole method on the embedded default, in one command:
# scenes -> SFT -> RLFT (learner + 2 actors over Zenoh) -> the shuffled-reward control -> open/closed-loop eval
# (and SFT's plans driven as far as RLFT's, a control)
# -> paired comparisons -> runs/demo/report.md
# Extra arguments are passed to every python command as config overrides, e.g. --set rl.steps=50
# (reward.* settings go to the learners only: actors score with the reward their learner sends).
set -euo pipefail
cd "$(dirname "$0")/.."
start=$(date +%s)
bash scripts/setup.sh
. .venv/bin/activate
export MPLBACKEND=Agg SDL_VIDEODRIVER=dummy
DEMO=${DEMO:-runs/demo}              # where it all goes (DEMO=runs/other keeps a second demo beside the first)
OPEN_SCENES=${OPEN_SCENES:-2000}     # open-loop eval scenes (the paired tests need many)
CLOSED_SCENES=${CLOSED_SCENES:-500}  # closed-loop eval scenes
SAMPLES=${SAMPLES:-2}                # sampled plans per scene scored open loop (the cost RLFT optimises)
mkdir -p "$DEMO"
say() { printf '\n== [%s, %ds] %s\n' "$(date +%H:%M:%S)" "$(( $(date +%s) - start ))" "$*"; }
actor_args=()  # "$@" without reward.* settings
skip=0
for a in "$@"; do
  if [ "$skip" = 1 ]; then skip=0; case $a in reward.*) continue ;; *) actor_args+=(--set "$a"); continue ;; esac; fi
  case $a in --set) skip=1 ;; --set=reward.*) ;; *) actor_args+=("$a") ;; esac
done

say "1/6 scenes (data/synthetic/train and eval)"
if [ -f data/synthetic/.done ]; then
  echo "data/synthetic exists: reusing it (delete data/synthetic to regenerate)"
else
  python -m sim.make_scenes "$@"
  touch data/synthetic/.done
fi
python -m sim.scenes info 'data/synthetic/eval/*' | tail -n 3

say "2/6 SFT -> $DEMO/sft"
resume=(); ls -d "$DEMO"/sft/checkpoints/step_* >/dev/null 2>&1 && resume=(--resume)
python -m learner --stage sft --out "$DEMO/sft" "${resume[@]}" "$@"
SFT_CKPT=$(ls -d "$DEMO"/sft/checkpoints/step_* | sort | tail -n 1)

rlft() {  # rlft OUT [learner-only overrides...]: python -m learner + python -m actors --n 2 over Zenoh
  local out=$1; shift
  local resume=(); ls -d "$out"/checkpoints/step_* >/dev/null 2>&1 && resume=(--resume)
  python -m learner --stage rlft --init "$SFT_CKPT" --out "$out" "${resume[@]}" "$@" &
  local learner_pid=$!
  trap "kill $learner_pid 2>/dev/null || true" EXIT
  python -m actors --n 2 --run "$(basename "$out")" "${actor_args[@]}" \
    2> >(grep --line-buffered -E "joined|stop|rollouts \(" >&2) || true
  wait "$learner_pid"
  trap - EXIT
  python -m magnified.io.archive info "$out/rollouts" | head -n 12
}

say "3/6 RLFT: python -m learner + python -m actors --n 2 -> $DEMO/rlft"
rlft "$DEMO/rlft" "$@"
say "4/6 the control: the same RLFT with each batch's rewards shuffled across its plans -> $DEMO/control"
rlft "$DEMO/control" "$@" --set reward.shuffle=true

say "5/6 evaluation on data/synthetic/eval: open loop on $OPEN_SCENES scenes, closed loop on $CLOSED_SCENES"
for policy in constant_velocity sft rlft control; do
  case $policy in
    sft) spec=$SFT_CKPT ;;
    rlft|control) spec=$(ls -d "$DEMO/$policy"/checkpoints/step_* | sort | tail -n 1) ;;
    *) spec=$policy ;;
  esac
  # two single-threaded simulation workers fill the 2 cores (constant velocity needs no model)
  workers=2; samples=(--samples "$SAMPLES"); [ "$policy" = constant_velocity ] && workers=1 && samples=()
  echo "-- $policy ($spec), open loop"
  OMP_NUM_THREADS=1 python -m sim.closed_loop_eval --policy "$spec" --scenes 'data/synthetic/eval/*' \
    --out "$DEMO/eval/open/$policy" --replan-every 80 --num-scenes "$OPEN_SCENES" "${samples[@]}" \
    --workers "$workers" "$@" | tail -n 2
  [ "$policy" = control ] && continue  # the control is judged open loop, against RLFT
  echo "-- $policy ($spec), closed loop"
  OMP_NUM_THREADS=1 python -m sim.closed_loop_eval --policy "$spec" --scenes 'data/synthetic/eval/*' \
    --out "$DEMO/eval/closed/$policy" --num-scenes "$CLOSED_SCENES" --video 1 --workers "$workers" "$@" | tail -n 2
done

# the third control: SFT's plans driven as far as RLFT's (driving less far alone lowers both rates)
share=$(python -c 'import sys; from sim.eval.baselines import matching_share; print(matching_share(*sys.argv[1:]))' \
  "$DEMO/eval/open/sft" "$DEMO/eval/open/rlft")
echo "-- sft_slowed: SFT with --progress-scale $share (RLFT's route progress), open loop"
OMP_NUM_THREADS=1 python -m sim.closed_loop_eval --policy "$SFT_CKPT" --scenes 'data/synthetic/eval/*' \
  --out "$DEMO/eval/open/sft_slowed" --replan-every 80 --num-scenes "$OPEN_SCENES" --progress-scale "$share" \
  --workers 2 "$@" | tail -n 2

say "6/6 report: paired comparisons (python -m sim.compare) -> $DEMO/report.md"
python -m experiments.report "$DEMO" --elapsed-s $(( $(date +%s) - start ))
