#!/usr/bin/env bash
# The paper's Table 13 (reconstruction target: the first frame of the clip, the default, vs the last), 3 training
# seeds each, beside the paper's numbers. Each trial pretrains the full JVPM reconstructing that frame
# (`fvla pretrain recon_frame=last`), aligns its w/ JVPM student and evaluates it (sweeps/recon_frame); the base sweep
# (sweeps/recon_frame_base: the pipeline at its defaults) gives the first-frame row, the wo/ JVPM student and the
# reference rows on the same seeds.
#
#   launchers/ablate_recon_frame.sh STORE [pipeline overrides...]
#   launchers/ablate_recon_frame.sh runs/pipeline/store
#
# The last-frame target is another latent cache (its recon_target differs): the launcher first builds it on STORE
# with the store's own tokenizer weights, loaded, not refitted (`fvla tokenizer store=STORE preset=wan2.2
# pretrained_path=STORE/tokenizer/compact recon_frame=last ...`; with model=paper, the Wan2.2 VAE of vae_path). A plain
# `fvla tokenizer store=STORE recon_frame=last` would refit the VAE when its fit settings differ from the store's fit
# (the pipeline fits 150 steps, the stage's default is 300) and delete the caches of the old weights.
# Table: sweeps/recon_frame/ablation.md and .json. Environment: launchers/ablate_common.sh.
#
# Expected wall time on the 2-core machine at the CPU defaults (pretrain 300 steps, the students 1,000 at patch 4,
# the reference 2,500, 10 test episodes per task on PickCube + PushCube, limit 100), MEASURED on a short run of this
# launcher and scaled to those steps by `fvla sweep-time` (2026-12-24, AMD EPYC 2 cores, alone; docs/analyses.md
# "Ablations", wall times): a base trial 18.1 min (the pipeline at its defaults: the short runs' base and default
# trials' stages, scheduled together; shared by every launcher with BASE_NAME), the last-frame cache ~1.5 min, a
# last-frame trial 10.9 min; 3 base + 3 variant trials: about 1.5 h (0.6 h with a shared, finished BASE_NAME).
set -euo pipefail
cd "$(dirname "$0")/.."
source launchers/ablate_common.sh
ablate_setup recon_frame "$@"
horizon=$(override_value horizon) frames=$(override_value frames)  # the clip strategy of every trial (default 17, all)
ablate_cache "${horizon:-17}" "${frames/null/}" last
ablate_base
ablate_sweep "$name" recon_frame=last baseline=false references=false
ablate_table
