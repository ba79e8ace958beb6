#!/usr/bin/env bash
# The paper's Table 12 (video encoding: each frame encoded on its own and the frames' tokens concatenated in time, vs
# the 3D VAE over the clip, the default), 3 training seeds each, beside the paper's numbers. Each trial pretrains the
# full JVPM on that encoding's tokens (`fvla pretrain encoding=clip|per_frame`), aligns its w/ JVPM student (whose F_a
# has one token per motor token of that teacher: 4x-ish more per-frame) and evaluates it (sweeps/encoding:
# per_frame); the base sweep (sweeps/encoding_base: the pipeline at its defaults) gives the clip row, the wo/ JVPM
# student and the reference rows on the same seeds.
#
#   launchers/ablate_encoding.sh STORE [pipeline overrides...]
#   launchers/ablate_encoding.sh runs/pipeline/store
#
# The paper's single-frame encoder is a pretrained VQ-GAN; here each frame goes through the same VAE weights on its own
# (its image mode: a 1-frame clip), so the table isolates joint temporal encoding (fvla_rl/models/tokenizer.py).
# The per-frame tokens are another latent cache: the launcher first builds it on STORE with the store's own tokenizer
# weights, loaded, not refitted (launchers/ablate_common.sh ablate_cache). Table: sweeps/encoding/ablation.md and .json,
# with each trial's pretrain time per step in the trials' stages.json. Environment: launchers/ablate_common.sh.
#
# Expected wall time on the 2-core machine at the CPU defaults (pretrain 300 steps, the students 1,000 at patch 4,
# the reference 2,500, 10 test episodes per task on PickCube + PushCube, limit 100), MEASURED on a short run of this
# launcher and scaled to those steps by `fvla sweep-time` (2026-12-24, AMD EPYC 2 cores, alone; docs/analyses.md
# "Ablations", wall times): a base trial 18.1 min (the pipeline at its defaults: the short runs' base and default
# trials' stages, scheduled together; shared by every launcher with BASE_NAME), the per-frame cache ~2-3 min,
# a per-frame trial 19.6 min (pretrain 4.3x, the student 1.3x a clip trial's: 3.4x the tokens); 3 base + 3
# variant trials: about 1.9 h (1.0 h with a shared, finished BASE_NAME).
set -euo pipefail
cd "$(dirname "$0")/.."
source launchers/ablate_common.sh
ablate_setup encoding "$@"
horizon=$(override_value horizon) frames=$(override_value frames) recon=$(override_value recon_frame)
ablate_cache "${horizon:-17}" "${frames/null/}" "${recon:-first}" per_frame
ablate_base
ablate_sweep "$name" encoding=per_frame baseline=false references=false
ablate_table
