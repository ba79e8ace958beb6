#!/usr/bin/env bash
# The paper's Table 5 (Joint Visuomotor Gate variants), 3 training seeds per variant, beside the paper's numbers:
#   (a) no future guidance: the wo/ JVPM student (align_weight=0)                       -> sweeps/gating_base
#   (d) the full gated JVPM: the pipeline's default w/ JVPM student                       -> sweeps/gating_base
#   (b) motor tokens only, (c) split + reconstruction without the gate: each pretrains with
#       `fvla pretrain ablation=<letter>`, aligns its w/ JVPM student and evaluates it  -> sweeps/gating (ablation=b,c)
# The base sweep is the pipeline at its defaults: it also trains and evaluates the reference rows (demonstrator,
# reference CNN) on the same seeds, and its (d) row is every other table's default row (launchers/ablate_common.sh).
#
#   launchers/ablate_gating.sh STORE [pipeline overrides...]
#   launchers/ablate_gating.sh runs/pipeline/store                      # CPU scale (the pipeline's defaults)
#   launchers/ablate_gating.sh runs/pipeline/store model=paper vae_path=DIR vlm_path=DIR    # paper scale (GPU)
#   SEEDS=0,1 BASE_NAME=ablate_base launchers/ablate_gating.sh runs/pipeline/store     # 2 seeds; a base shared by tables
#
# STORE: one store with its tokenizer and latent cache (`fvla pipeline`'s runs/pipeline/store, or `fvla collect` +
# `fvla tokenizer`); relative paths are from the repository root. No trial recollects or refits anything.
# Table: sweeps/gating/ablation.md and .json (`fvla ablation-table sweeps/gating_base sweeps/gating --table gating`).
#
# Expected wall time on the 2-core machine at the CPU defaults (pretrain 300 steps, the students 1,000 at patch 4,
# the reference 2,500, 10 test episodes per task on PickCube + PushCube, limit 100), MEASURED on a short run of this
# launcher and scaled to those steps by `fvla sweep-time` (2026-12-24, AMD EPYC 2 cores, alone; docs/analyses.md
# "Ablations", wall times): a base trial 18.1 min (the pipeline at its defaults: the short runs' base and default
# trials' stages, scheduled together; shared by every launcher with BASE_NAME), a (b) / (c) trial 10.1 / 9.5 min;
# 3 base + 6 variant trials: about 1.9 h (1.0 h with a shared, finished BASE_NAME). model=paper: no GPU figures
# exist yet (docs/benchmarks.md).
set -euo pipefail
cd "$(dirname "$0")/.."
source launchers/ablate_common.sh
ablate_setup gating "$@"
ablate_base
ablate_sweep "$name" ablation=b,c baseline=false references=false
ablate_table
