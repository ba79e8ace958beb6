#!/usr/bin/env bash
# The paper's lambda sweep (Tab. 11: recon_weight 0.5, 1.0, 1.5), each trial judged by closed-loop success:
# per trial the pipeline pretrains with that lambda, aligns (w/ JVPM only) and evaluates, on ONE shared store
# (collected and tokenized once, by `fvla pipeline` or `fvla collect` + `fvla tokenizer`; no trial recollects).
#
#   launchers/sweep_lambda.sh STORE [overrides...]
#   launchers/sweep_lambda.sh runs/pipeline/store                     # ~3 x 9 min here (2 cores, CPU defaults)
#
# Expected time on this 2-core machine with the CPU defaults (pretrain 300 steps, align 200, 10 episodes per
# task): about 9 minutes per trial, 27 minutes for the three (measured per stage in docs/results.md).
set -euo pipefail
cd "$(dirname "$0")/.."
store=${1:?usage: launchers/sweep_lambda.sh STORE [overrides...]  (a store with its tokenizer and latent cache)}
shift
exec launchers/sweep.sh "${SWEEP_NAME:-lambda}" pipeline "store=$store" baseline=false recon_weight=0.5,1.0,1.5 "$@"
