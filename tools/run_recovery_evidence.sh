#!/usr/bin/env bash
# The product default's artifacts and evidence for some models: recovery DB, detector suite,
# detection (rewind, paper, timeout beside the baselines) and success (none, perturb, paper;
# plain, rewind, paper_mode). Usage: tools/run_recovery_evidence.sh EPISODES MODEL...
# (tools/run_evidence.sh runs it for every shipped model). ARMS=rewind re-runs the product default
# alone (the paper_mode arm is kept from the earlier run on the same seeds, and says so);
# BUILD_DB=0 keeps the recovery DB as it is.
set -euo pipefail
PY=${PYTHON:-.venv/bin/python}
R="$PY -m rewind.cli"
ART=rewind/artifacts
EPISODES=$1; shift
DETECTION_EPISODES=${DETECTION_EPISODES:-60}
ARMS=${ARMS:-rewind,paper_mode}
BUILD_DB=${BUILD_DB:-1}
for m in "$@"; do
  task=${m%%/*}
  ds=$($PY -c "import json,sys; print(json.load(open('$ART/$m/manifest.json'))['provenance']['dataset'])")
  [ -d "$ds" ] || { echo "missing dataset $ds (tools/make_artifacts.sh makes it)"; exit 1; }
  echo "== $m ($(date +%T))"
  if [ "$BUILD_DB" = 1 ]; then
    $R build-db --dataset "$ds" --policy "$ART/$m" --keyframes recovery --out "$ART/$m/recovery_db"
  fi
  # The scene detector (the tracked objects' one-step moves, in the frame the model's clients send
  # scenes in) is in every suite but pick_place/act's and handover/act_fm's: on 20 tuning seeds it
  # rescued more, or as many, on the paper protocol and lost nothing unperturbed on the other
  # models; on pick_place/act it rescued one fewer and lost two, and on handover/act_fm 60 tuning
  # seeds (38 -> 33 of 60) undid the 20 seeds' 11 -> 12 (results/tuning_scene_detector.json,
  # results/tuning_scene_detector_60.json, docs/recovery.md). The suites that also hold the hold
  # score: five detectors at a 5% budget need at least 99 calibration successes for a finite
  # bound; the ACT ones on 200, pick_place's flow-matching and camera ones (costlier rollouts) on
  # 100. drawer/act and drawer/act_fm hold the default three and the scene detector, four, on 80
  # (at least 79); handover/act_fm keeps the default three on 60 (on it and on drawer/act the hold
  # score lost or changed nothing on tuning seeds).
  case "$m" in
    pick_place/act) suite_args=(--calibration-episodes 200 --detectors progress,change,grip,hold) ;;
    # handover/act's budget is 2% (each bound the largest of its 200 successes): on 40 tuning seeds
    # it rescued as many or more in every condition (results/tuning_budget.json); on
    # pick_place/act it cost 1 unperturbed and 3 hard-suite episodes, so that suite keeps 5%.
    handover/act)
      suite_args=(--calibration-episodes 200 --detectors progress,change,grip,hold,scene --alpha-total 0.02) ;;
    # pick_place/act_fm's gate also leaves its first chunks' startup transient out (--gate-from
    # 10, chosen on tuning seeds, results/tuning_gate.json, docs/recovery.md).
    pick_place/act_fm)
      suite_args=(--calibration-episodes 100 --detectors progress,change,grip,hold,scene --gate-from 10) ;;
    pick_place/act_vision)
      suite_args=(--calibration-episodes 100 --detectors progress,change,grip,hold,scene) ;;
    handover/act_fm) suite_args=() ;;
    *) suite_args=(--calibration-episodes 80 --detectors progress,change,grip,scene) ;;
  esac
  $R eval suite --task "$task" --policy "$ART/$m" "${suite_args[@]}"
  $R eval detection --task "$task" --policy "$ART/$m" --episodes "$DETECTION_EPISODES"
  # The product default with the model's own settings where it ships them ($ART/$m/safeguard.json).
  $R eval success --task "$task" --policy "$ART/$m" --episodes "$EPISODES" --arms "$ARMS"
done
echo "== done ($(date +%T))"
