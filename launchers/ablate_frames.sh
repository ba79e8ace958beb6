#!/usr/bin/env bash
# The paper's frame-strategy study, 3 training seeds per variant, beside what the paper reports:
#   frame density (Fig. 4, frame indices of Tab. 16): 2, 5 or 9 frames of a 17-frame window -> sweeps/frames
#   horizon (Fig. 5): 9-, 13- or 21-frame windows, every frame                               -> sweeps/frames_horizon
# Each trial pretrains the full JVPM on clips of that strategy, aligns its w/ JVPM student (whose token count follows
# the clip) and evaluates it; the base sweep (sweeps/frames_base: the pipeline at its defaults) gives the row of all
# 17 frames of a 17-frame window (Fig. 4's densest, Fig. 5's horizon 17), the wo/ JVPM student and the reference rows.
# Figs. 4 and 5 carry no values in the paper's source: the table states the paper's claims (17 > 9 > 5 > 2 frames;
# horizon best at 17) instead of numbers.
#
#   launchers/ablate_frames.sh STORE [pipeline overrides...]
#   launchers/ablate_frames.sh runs/pipeline/store
#
# Every strategy has its own latent cache: the launcher first builds the six that STORE lacks (horizon 17 with 2, 5, 9
# frames; horizons 9, 13, 21) with the store's own tokenizer weights, loaded, not refitted (`fvla tokenizer store=STORE
# preset=wan2.2 pretrained_path=STORE/tokenizer/compact horizon=H frames=F ...`; with model=paper, the Wan2.2 VAE of
# vae_path): `fvla tokenizer store=STORE horizon=H` alone would refit the compact VAE for that horizon and delete the
# caches every other variant reads. The paper's VAE is frozen and shared by every strategy; so are these weights.
# Table: sweeps/frames/ablation.md and .json (`fvla ablation-table sweeps/frames_base sweeps/frames
# sweeps/frames_horizon --table frames`). Environment: launchers/ablate_common.sh.
#
# Expected wall time on the 2-core machine at the CPU defaults (pretrain 300 steps, the students 1,000 at patch 4,
# the reference 2,500, 10 test episodes per task on PickCube + PushCube, limit 100), MEASURED on a short run of this
# launcher and scaled to those steps by `fvla sweep-time` (2026-12-24, AMD EPYC 2 cores, alone; docs/analyses.md
# "Ablations", wall times): a base trial 18.1 min (the pipeline at its defaults: the short runs' base and default
# trials' stages, scheduled together; shared by every launcher with BASE_NAME), the six caches ~7 min, a
# density trial 9.7-10.2 min (2, 5, 9 frames), a horizon trial 9.5-10.7 min (9, 13, 21); 3 base + 18 variant trials:
# about 4.1 h (3.2 h with a shared, finished BASE_NAME).
set -euo pipefail
cd "$(dirname "$0")/.."
source launchers/ablate_common.sh
ablate_setup frames "$@"
for f in 2 5 9; do ablate_cache 17 "$f" first; done
for h in 9 13 21; do ablate_cache "$h" "" first; done
ablate_base
ablate_sweep "$name" frames=2,5,9 baseline=false references=false         # horizon 17 (the default)
ablate_sweep "${name}_horizon" horizon=9,13,21 baseline=false references=false  # every frame (the default)
ablate_table
