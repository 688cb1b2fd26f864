#!/usr/bin/env bash
# `make artifacts`: every task's ACT and ACT-FM model (plus pick_place/act_vision), each with
# its measured success (results/policies.json), calibration and checkpoint DB, shipped as
# package data under rewind/artifacts/<task>/<name>/ (fp16 weights).
# Re-running resumes each training run in models/ (a finished one is just re-exported).
# Long: ~10-30 min of training per state-only model and ~45 min for act_vision on one CPU thread each.
# Override with TASKS="pick_place" ACT_STEPS=12000 FM_STEPS=10000 VISION_STEPS=24000 EPISODES=50;
# drawer's demonstrations are 2.6x longer than pick_place's, so it trains for DRAWER_STEPS=30000
# (about as many epochs). `tools/make_artifacts.sh ship <task> <name> <run dir> <dataset>` re-ships
# one trained model (export, rollouts, calibrations, checkpoint DB).
set -euo pipefail
PY=${PYTHON:-.venv/bin/python}
R="$PY -m rewind.cli"
TASKS=${TASKS:-"pick_place drawer handover"}
ACT_STEPS=${ACT_STEPS:-12000}
FM_STEPS=${FM_STEPS:-10000}
VISION_STEPS=${VISION_STEPS:-24000}
EPISODES=${EPISODES:-50}
DRAWER_STEPS=${DRAWER_STEPS:-30000}
THREADS=${THREADS:-1}  # torch threads for rollouts (1 leaves a core free on a 2-core box)

ship() {  # ship <task> <name> <models dir> <dataset>
  local task=$1 name=$2 src=$3 data=$4 dst=rewind/artifacts/$1/$2
  rm -rf "$dst"
  $PY -m rewind.policies.export "$src" "$dst" --dtype float16
  $R rollout --task "$task" --policy "$dst" --episodes "$EPISODES" --threads "$THREADS" --out "runs/$task/$name/eval" \
    --results results/policies.json
  $R rollout --task "$task" --policy "$dst" --episodes "$EPISODES" --threads "$THREADS" --seed-start 300000 --out "runs/$task/$name/calib"
  # Per-step (pooled) thresholds: an episode_max one at alpha 0.001 would need ~1000 successful
  # episodes, and `rewind calibrate` refuses to write a threshold that never alarms.
  $R calibrate --rollouts "runs/$task/$name/calib" --policy "$dst" --alpha 0.001 --modes pooled --out "$dst/calibration"
  $R calibrate --rollouts "runs/$task/$name/calib" --policy "$dst" --alpha 0.05 --modes pooled --out "$dst/calibration/alpha_0.05"
  # The smoothed statistic the demo alarms on (EMA 0.98), from its own held-out rollouts.
  $R rollout --task "$task" --policy "$dst" --episodes 40 --threads "$THREADS" --seed-start 200000 --out "runs/$task/$name/calib_smoothed"
  $R calibrate --rollouts "runs/$task/$name/calib_smoothed" --policy "$dst" --alpha 0.001 --ema 0.98 \
    --modes pooled --out "$dst/calibration/smoothed"
  $R build-db --dataset "$data" --policy "$dst" --keyframes heuristic --out "$dst/checkpoint_db"
  # The product default: the recovery checkpoints and the detector suite (60 calibration successes).
  $R build-db --dataset "$data" --policy "$dst" --keyframes recovery --out "$dst/recovery_db"
  $R eval suite --task "$task" --policy "$dst" --threads "$THREADS"
}

if [ "${1:-}" = ship ]; then
  shift
  ship "$@"
  exit 0
fi

for task in $TASKS; do
  act_steps=$ACT_STEPS fm_steps=$FM_STEPS
  [ "$task" = drawer ] && act_steps=$DRAWER_STEPS fm_steps=$DRAWER_STEPS
  [ -d "data/$task" ] || $R demos --task "$task" --episodes 50 --out "data/$task" --no-cameras
  $R train --dataset "data/$task" --policy act --out "models/$task/act" --steps "$act_steps" --threads 1 --resume
  ship "$task" act "models/$task/act" "data/$task"
  $R train --dataset "data/$task" --policy act_fm --out "models/$task/act_fm" --steps "$fm_steps" --threads 1 --resume
  ship "$task" act_fm "models/$task/act_fm" "data/$task"
done

if [[ " $TASKS " == *" pick_place "* ]]; then
  [ -d data/pick_place_vision ] || $R demos --task pick_place --episodes 50 --out data/pick_place_vision --cameras
  $R train --dataset data/pick_place_vision --policy act --cameras scene --out models/pick_place/act_vision \
    --steps "$VISION_STEPS" --threads 1 --resume
  ship pick_place act_vision models/pick_place/act_vision data/pick_place_vision
fi
