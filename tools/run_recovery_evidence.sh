#!/usr/bin/env bash
# The product default's artifacts and evidence for some models: recovery DB, detector suite,
# detection (rewind, paper, timeout beside the baselines) and success (none, perturb, paper;
# plain, rewind, paper_mode). Usage: tools/run_recovery_evidence.sh EPISODES MODEL...
# (tools/run_evidence.sh runs it for every shipped model).
set -euo pipefail
PY=${PYTHON:-.venv/bin/python}
R="$PY -m rewind.cli"
ART=rewind/artifacts
EPISODES=$1; shift
DETECTION_EPISODES=${DETECTION_EPISODES:-60}
for m in "$@"; do
  task=${m%%/*}
  ds=$($PY -c "import json,sys; print(json.load(open('$ART/$m/manifest.json'))['provenance']['dataset'])")
  [ -d "$ds" ] || { echo "missing dataset $ds (tools/make_artifacts.sh makes it)"; exit 1; }
  echo "== $m ($(date +%T))"
  $R build-db --dataset "$ds" --policy "$ART/$m" --keyframes recovery --out "$ART/$m/recovery_db"
  # The models whose suites hold the hold score: four detectors at a 5% budget need at least 79
  # calibration successes (docs/recovery.md); the ACT ones on 200, pick_place's flow-matching and
  # camera ones (costlier rollouts) on 100; the others keep the default three on 60 (on
  # handover/act_fm and drawer/act the hold score lost or changed nothing on tuning seeds).
  case "$m" in
    pick_place/act|handover/act) suite_args=(--calibration-episodes 200 --detectors progress,change,grip,hold) ;;
    # pick_place/act_fm's gate also leaves its first chunks' startup transient out (--gate-from
    # 10, chosen on tuning seeds, results/tuning_gate.json, docs/recovery.md).
    pick_place/act_fm)
      suite_args=(--calibration-episodes 100 --detectors progress,change,grip,hold --gate-from 10) ;;
    pick_place/act_vision)
      suite_args=(--calibration-episodes 100 --detectors progress,change,grip,hold) ;;
    *) suite_args=() ;;
  esac
  $R eval suite --task "$task" --policy "$ART/$m" "${suite_args[@]}"
  $R eval detection --task "$task" --policy "$ART/$m" --episodes "$DETECTION_EPISODES"
  # The product default with the model's own settings where it ships them ($ART/$m/safeguard.json).
  $R eval success --task "$task" --policy "$ART/$m" --episodes "$EPISODES"
done
echo "== done ($(date +%T))"
