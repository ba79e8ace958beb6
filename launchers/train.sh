#!/usr/bin/env bash
# Data-parallel training (DDP, fvla_rl/runs/distributed.py) of `pretrain` or `align` under torchrun.
#
#   launchers/train.sh 2 pretrain store=data/store batch_size=32     # 2 processes here (gloo), 16 windows each
#   launchers/train.sh 8 align store=... teacher=... model=paper     # the 8 GPUs of this node (NCCL)
#   launchers/train.sh 8 align ... model=paper parallel=fsdp          # FSDP2: weights / AdamW state sharded over the ranks
#
# batch_size is the global batch (split over the ranks and grad_accum micro-batches). Only rank 0 writes the run
# directory, logs and checkpoints; rerunning the same command with the same NPROC resumes.
# Several machines: give torchrun's rendezvous flags in TORCHRUN_ARGS, the same on every node but --node-rank:
#   TORCHRUN_ARGS="--nnodes=2 --node-rank=0 --rdzv-backend=c10d --rdzv-endpoint=host0:29500 --rdzv-id=job1" \
#       launchers/train.sh 8 pretrain store=/shared/store run_root=/shared/runs
# (the store and run_root must be on a filesystem every node sees). Without TORCHRUN_ARGS: --standalone.
set -euo pipefail
cd "$(dirname "$0")/.."
nproc=${1:?usage: launchers/train.sh NPROC STAGE [hydra overrides...]}
stage=${2:?usage: launchers/train.sh NPROC STAGE [hydra overrides...]  (STAGE: pretrain | align)}
shift 2
case "$stage" in
  pretrain|align) ;;
  *) echo "error: STAGE must be pretrain or align (the training stages), got '$stage'" >&2; exit 2 ;;
esac
py=${FVLA_PYTHON:-.venv/bin/python}
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}   # one intra-op thread per rank unless told otherwise
# shellcheck disable=SC2086  # TORCHRUN_ARGS is a list of flags
exec "$py" -m torch.distributed.run --nproc-per-node="$nproc" ${TORCHRUN_ARGS:---standalone} -m "fvla_rl.stages.$stage" "$@"
