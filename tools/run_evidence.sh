#!/usr/bin/env bash
# `make evidence`: the paper's tables for every shipped model (results/*.json, *.md, figures/),
# with the product default and the paper's configuration side by side,
# then results/README.md. Rollouts are cached under runs/eval/, so a re-run only redoes what changed.
# Long: roughly 5-20 min per model on one CPU thread (act_fm and act_vision are the slow ones).
# Override with MODELS="drawer/act handover/act" EPISODES=50 DETECTION_EPISODES=60, and choose the
# parts with PARTS="models ablations timing report" (the default: all).
set -euo pipefail
PY=${PYTHON:-.venv/bin/python}
R="$PY -m rewind.cli"
ART=rewind/artifacts
MODELS=${MODELS:-$(cd $ART && ls -d */act */act_fm */act_vision 2>/dev/null | sort)}
EPISODES=${EPISODES:-50}
DETECTION_EPISODES=${DETECTION_EPISODES:-60}
PARTS=" ${PARTS:-models ablations timing report} "

if [[ $PARTS == *" models "* ]]; then
  # Per model: the recovery checkpoint DB and the detector suite (the product default), then
  # detection (rewind, paper, timeout beside the baselines) and success (none, perturb, paper;
  # plain policy, product default, paper mode): tools/run_recovery_evidence.sh.
  # shellcheck disable=SC2086
  DETECTION_EPISODES=$DETECTION_EPISODES PYTHON=$PY tools/run_recovery_evidence.sh "$EPISODES" $MODELS
fi

# Ablations of the default pick_place/act (the perturbed condition is where respawns matter).
if [[ $PARTS == *" ablations "* ]] && [ -d "$ART/pick_place/act" ]; then
  $R eval ablations --task pick_place --policy "$ART/pick_place/act" --episodes "$EPISODES" --condition perturb \
    --annotations "$ART/pick_place/keyframes/manual.json"
  $R eval ablations --task pick_place --policy "$ART/pick_place/act" --episodes "$EPISODES" --condition none \
    --only respawn_target,start_pose_statistic,keyframes --annotations "$ART/pick_place/keyframes/manual.json"
fi
if [[ $PARTS == *" timing "* ]]; then $R eval timing --policy "$ART/pick_place/act"; fi
if [[ $PARTS == *" report "* ]]; then $R eval report; fi
