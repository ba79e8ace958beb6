#!/usr/bin/env bash
# PPO fine-tuning (`fvla rl`, fvla_rl/stages/rl.py) with WORKERS Ray workers, one ManiSkill env each.
#
#   launchers/rl.sh 2 policy=runs/align/default/model task=PushCube iterations=20      # this machine (2 cores: ~4 min)
#   RAY_ADDRESS=auto launchers/rl.sh 32 policy=/shared/runs/align/x/model frames_per_batch=512 run_root=/shared/runs
#
# Without RAY_ADDRESS the stage starts a private local Ray with WORKERS CPUs (the learner runs in this process).
# With RAY_ADDRESS (e.g. `auto` on a node of a cluster started with `ray start`), the workers are scheduled on the
# cluster, one CPU each, and receive the new weights after every update. frames_per_batch must be a multiple of
# WORKERS. Rerunning the same command resumes from the last checkpoint.
set -euo pipefail
cd "$(dirname "$0")/.."
workers=${1:?usage: launchers/rl.sh WORKERS [hydra overrides...]}
shift
py=${FVLA_PYTHON:-.venv/bin/python}
extra=()
[ -n "${RAY_ADDRESS:-}" ] && extra+=("ray_address=${RAY_ADDRESS}")
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
exec "$py" -m fvla_rl.stages.rl workers="$workers" "${extra[@]}" "$@"
