#!/usr/bin/env bash
# The paper's Table 11 (reconstruction weight lambda = recon_weight 0.5, 1.0, 1.5), 3 training seeds per value, judged
# by closed-loop success beside the paper's numbers. Each trial pretrains the full JVPM with that lambda, aligns its
# w/ JVPM student and evaluates it (sweeps/lambda); the base sweep (sweeps/lambda_base) gives the wo/ JVPM student
# (no future guidance) and the reference rows on the same seeds. launchers/sweep_lambda.sh is the one-seed version.
#
#   launchers/ablate_lambda.sh STORE [pipeline overrides...]
#   launchers/ablate_lambda.sh runs/pipeline/store
#   launchers/ablate_lambda.sh runs/pipeline/store model=paper vae_path=DIR vlm_path=DIR
#
# STORE: one store with its tokenizer and latent cache; lambda changes no token, so no cache is built.
# Table: sweeps/lambda/ablation.md and .json (`fvla ablation-table sweeps/lambda_base sweeps/lambda --table lambda`).
# Environment (SEEDS, SWEEP_NAME, BASE_NAME, SWEEP_ROOT): launchers/ablate_common.sh.
#
# Expected wall time on the 2-core machine at the CPU defaults (pretrain 300 steps, the students 1,000 at patch 4,
# the reference 2,500, 10 test episodes per task on PickCube + PushCube, limit 100), MEASURED on a short run of this
# launcher and scaled to those steps by `fvla sweep-time` (2026-12-24, AMD EPYC 2 cores, alone; docs/analyses.md
# "Ablations", wall times): a base trial 10.3 min (shared by every launcher with BASE_NAME), a lambda trial 10.7-10.9 min;
# 3 base + 9 lambda trials: about 2.1 h (1.6 h with a shared, finished BASE_NAME).
set -euo pipefail
cd "$(dirname "$0")/.."
source launchers/ablate_common.sh
ablate_setup lambda "$@"
ablate_base
ablate_sweep "$name" recon_weight=0.5,1.0,1.5 baseline=false references=false
ablate_table
