#!/usr/bin/env bash
# A beta sweep of the alignment weight (the paper gives no value; our default is 1.0 -> 0 on a cosine):
# align_weight 0 (the wo/ JVPM baseline), 0.5, 1.0, 2.0 from one pretrained teacher, each trial an align run.
#
#   launchers/sweep_beta.sh STORE TEACHER [overrides...]
#   launchers/sweep_beta.sh runs/pipeline/store runs/pipeline/pretrain/default/model     # ~4 x 1.5 min here
#
# Trials are judged by the held-out action loss (val/loss_action); for closed-loop success per trial run
# `fvla evaluate policy=sweeps/beta/align/trial_<n>/model` or sweep the pipeline (launchers/sweep.sh ... pipeline).
# Expected time on this 2-core machine with the CPU defaults (200 steps): about 1.5 minutes per trial.
set -euo pipefail
cd "$(dirname "$0")/.."
store=${1:?usage: launchers/sweep_beta.sh STORE TEACHER [overrides...]}
teacher=${2:?usage: launchers/sweep_beta.sh STORE TEACHER [overrides...]}
shift 2
exec launchers/sweep.sh "${SWEEP_NAME:-beta}" align "store=$store" "teacher=$teacher" align_weight=0,0.5,1.0,2.0 "$@"
