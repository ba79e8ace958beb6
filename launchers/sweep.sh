#!/usr/bin/env bash
# A Hydra multirun sweep of one stage, each trial in its own run directory under one sweep directory.
#
#   launchers/sweep.sh NAME STAGE [hydra overrides, sweeps among them...]
#   launchers/sweep.sh lam pretrain store=data/store recon_weight=0.5,1.0,1.5                  # basic launcher
#   launchers/sweep.sh lam pretrain store=data/store recon_weight=0.5,1.0,1.5 hydra/launcher=ray \
#       +hydra.launcher.ray.init.num_cpus=2 +hydra.launcher.ray.remote.num_cpus=1             # trials as Ray tasks
#   launchers/sweep.sh tpe pretrain store=data/store hydra/sweeper=optuna hydra.sweeper.n_trials=8 \
#       hydra.sweeper.direction=minimize 'recon_weight=interval(0.25,2.0)'                    # an Optuna TPE search
#   RAY_ADDRESS=auto launchers/sweep.sh ... hydra/launcher=ray                                # an existing Ray cluster
#
# Trials: sweeps/NAME/<stage>/trial_<n> (the stage's run directories, wandb group NAME, tagged with the swept
# values), Hydra's records in sweeps/NAME/hydra/<n>/. A failed trial (a crash, a NaN stop) is recorded and the
# others go on. `fvla sweep-summary sweeps/NAME/hydra` prints the table and writes sweep.png (also mid-sweep).
set -euo pipefail
cd "$(dirname "$0")/.."
name=${1:?usage: launchers/sweep.sh NAME STAGE [hydra overrides...]}
stage=${2:?usage: launchers/sweep.sh NAME STAGE [hydra overrides...]}
shift 2
py=${FVLA_PYTHON:-.venv/bin/python}
root=${SWEEP_ROOT:-sweeps}/$name
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
extra=()
if [ -n "${RAY_ADDRESS:-}" ]; then extra+=("+hydra.launcher.ray.init.address=${RAY_ADDRESS}"); fi
if [ "$stage" = pipeline ]; then
  place=("root=$root/trial_\${hydra:job.num}")   # a chain per trial: pretrain -> align -> evaluate
else
  place=("run_root=$root" "name=trial_\${hydra:job.num}")
fi
"$py" -m "fvla_rl.stages.$stage" -m "${place[@]}" "experiment=$name" "hydra.sweep.dir=$root/hydra" "${extra[@]}" "$@" || status=$?
echo "sweep $name: trials under $root; summary: $py -m fvla_rl.cli sweep-summary $root/hydra"
"$py" -m fvla_rl.cli sweep-summary "$root/hydra" || true
exit "${status:-0}"
