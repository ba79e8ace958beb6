#!/usr/bin/env bash
# The paper's Table 12 (video encoding: each frame encoded on its own and the frames' tokens concatenated in time, vs
# the 3D VAE over the clip, the default), 3 training seeds each, beside the paper's numbers. Each trial pretrains the
# full JVPM on that encoding's tokens (`fvla pretrain encoding=clip|per_frame`), aligns its w/ JVPM student (whose F_a
# has one token per motor token of that teacher: 4x-ish more per-frame) and evaluates it (sweeps/encoding); the base
# sweep (sweeps/encoding_base) gives the wo/ JVPM student and the reference rows on the same seeds.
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
# Expected wall time on the 2-core machine at the CPU defaults: an ESTIMATE (see launchers/ablate_gating.sh), not a
# measured run: the per-frame cache ~2-4 min (17 single-frame encodings per window instead of one 17-frame clip), ~7-12
# min per clip trial and more per per-frame trial (3.4x the clip tokens: docs/analyses.md "Ablations" gives the measured
# step times), ~11-17 min per base trial; 3 base + 6 variant trials: about 1.3-2.5 h.
set -euo pipefail
cd "$(dirname "$0")/.."
source launchers/ablate_common.sh
ablate_setup encoding "$@"
horizon=$(override_value horizon) frames=$(override_value frames) recon=$(override_value recon_frame)
ablate_cache "${horizon:-17}" "${frames/null/}" "${recon:-first}" per_frame
ablate_base
ablate_sweep "$name" encoding=clip,per_frame baseline=false references=false
ablate_table
