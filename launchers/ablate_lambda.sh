#!/usr/bin/env bash
# The paper's Table 11 (reconstruction weight lambda = recon_weight 0.5, 1.0, 1.5), 3 training seeds per value, judged
# by closed-loop success beside the paper's numbers. Each trial pretrains the full JVPM with lambda 0.5 or 1.5, aligns
# its w/ JVPM student and evaluates it (sweeps/lambda); the base sweep (sweeps/lambda_base: the pipeline at its
# defaults) gives lambda 1, the wo/ JVPM student (no future guidance) and the reference rows on the same seeds.
# launchers/sweep_lambda.sh is the one-seed version.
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
# "Ablations", wall times): a base trial 18.1 min (the pipeline at its defaults: the short runs' base and default
# trials' stages, scheduled together; shared by every launcher with BASE_NAME), a lambda 0.5 / 1.5 trial 10.8 / 10.7
# min; 3 base + 6 lambda trials: about 2.0 h (1.1 h with a shared, finished BASE_NAME).
set -euo pipefail
cd "$(dirname "$0")/.."
source launchers/ablate_common.sh
ablate_setup lambda "$@"
ablate_base
ablate_sweep "$name" recon_weight=0.5,1.5 baseline=false references=false
ablate_table
