#!/usr/bin/env bash
# Multi-worker demonstration collection.
#
#   launchers/collect.sh 2 tasks=[PickCube,PushCube] episodes_per_task=50          # this machine
#   RAY_ADDRESS=auto launchers/collect.sh 32 tasks=[StackCube] episodes_per_task=1000   # a Ray cluster
#
# Without RAY_ADDRESS the collect stage starts a private local Ray with WORKERS CPUs and stops it at
# the end. With RAY_ADDRESS (e.g. `auto` on a node of a cluster started with `ray start`), the
# workers are scheduled on the cluster, one CPU each; the store is written by this (driver) process.
set -euo pipefail
cd "$(dirname "$0")/.."
workers=${1:?usage: launchers/collect.sh WORKERS [hydra overrides...]}
shift
py=${FVLA_PYTHON:-.venv/bin/python}
extra=()
[ -n "${RAY_ADDRESS:-}" ] && extra+=("ray_address=${RAY_ADDRESS}")
exec "$py" -m fvla_rl.stages.collect workers="$workers" "${extra[@]}" "$@"
