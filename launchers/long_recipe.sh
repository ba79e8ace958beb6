#!/usr/bin/env bash
# The long CPU recipe: the main job's method at a scale that fits a 2-core machine in an afternoon, w/ vs wo/ JVPM
# over 3 training seeds on one store, read against the demonstrator and the reference CNN trained on the same data.
#
#   launchers/long_recipe.sh [pipeline overrides...]
#   launchers/long_recipe.sh                                  # the defaults below
#   EPISODES=50 SEEDS=0 launchers/long_recipe.sh align_steps=1500 eval_episodes=20   # a shorter run
#
# 1. collect EPISODES motion-planning demos per task (PickCube, PushCube) into $LONG_ROOT/store (Ray workers);
# 2. fit the compact tokenizer and its latent cache on it (the pipeline's tokenizer settings);
# 3. one `fvla pipeline` trial per training seed on that store (launchers/sweep.sh: sweeps/$SWEEP_NAME/trial_<n>):
#    pretrain -> the w/ JVPM student, the wo/ JVPM student, the reference CNN, each evaluated on the same test seeds
#    (100000.., eval_episodes per task, the imitation limit 100), the demonstrator on those seeds;
# 4. `fvla ablation-table` over the trials: per policy, success pooled over the seeds with 95% intervals, each
#    seed's success and their spread -> sweeps/$SWEEP_NAME/ablation.md (the rows (a) = wo/ JVPM, (d) = w/ JVPM).
#
# Environment: EPISODES (demos per task, default 100: the acting-policies issue's budget), SEEDS (default 0,1,2),
# LONG_ROOT (default runs/long), SWEEP_NAME (default long), FVLA_PYTHON (default .venv/bin/python). Further arguments
# are pipeline overrides for every trial (defaults here: align_steps=3000 align_batch_size=32 reference_steps=3300
# pretrain_steps=600 eval_episodes=50 recon_weight=0.5: the students' 3,000 steps x 32 were the first to place
# PickCube's cube on validation seeds, 7/20 against 1-2/20 with 50 demos or batch 16; docs/results.md "More demos").
# recon_weight=0.5 (the teacher's lambda; the paper's is 1, `recon_weight=1.0` restores it): at 100 demos over 3
# training seeds the w/ JVPM student's PickCube 24% -> 44% on validation scenes (p = 0.0004), PushCube 87% -> 86%;
# on the test scenes 21% -> 41% and 86% -> 80% (docs/results.md "λ = 0.5 at 100 demos", "The long recipe's
# defaults"). Measured on one machine; on another (2026-12-25, the code bit-identical) the same trials gave PickCube
# 26% and PushCube 84% (docs/results.md "The long recipe on one machine"): compare runs within one machine.
# model.backbone.patch_size=8: the students' 16 visual tokens per view, at which every number below was measured (the
# main job's students see 64, patch 4, since 2026-12-24; here, on validation scenes at 100 demos, patch 4 lost PickCube:
# 14/50 -> 6/50 at 3,000 x 32, 4/50 at 1,500 x 32, PushCube 42 -> 41 and 47; docs/results.md "The main job's patch 4
# in the long recipe").
# A rerun of the same command resumes: collect and the tokenizer skip what is done, finished trials are reused.
#
# Wall time on the 2-core machine (measured, docs/results.md "At the issue's budget"): collect ~17 min for 100 demos
# per task, tokenizer fit and latent cache 7.5 min, per trial 40 min alone (pretrain 3.5 min, the two students side
# by side 13-16 min with the reference 8-10 min after the first: ~22 min of training; 4 evaluations of 2 x 50
# episodes, 15 min): about 2.5 h for 3 seeds.
# EPISODES=150 recon_weight=1.0 (the defaults until 2026-12-24, outside the issue's budget; 2 seeds): w/ JVPM PushCube
# 92%, PickCube 37%; lambda 0.5 is unmeasured at 150 demos. Another seed later: its own SWEEP_NAME (a sweep of SEEDS=2
# alone numbers its trial trial_0: seed 0's directory, which refuses another seed).
set -euo pipefail
cd "$(dirname "$0")/.."
py=${FVLA_PYTHON:-.venv/bin/python}
root=${LONG_ROOT:-runs/long}
store=$root/store
episodes=${EPISODES:-100}
name=${SWEEP_NAME:-long}
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}

echo "[long] collect: $episodes demos per task into $store"
"$py" -m fvla_rl.stages.collect "store=$store" "tasks=[PickCube,PushCube]" "episodes_per_task=$episodes" workers=2 \
  resolution=64
echo "[long] tokenizer + latent cache on $store"
"$py" -m fvla_rl.stages.tokenizer "store=$store" steps=150 probe=false cache_stride=4
status=0
SWEEP_ROOT=${SWEEP_ROOT:-sweeps} launchers/sweep.sh "$name" pipeline "store=$store" "seed=${SEEDS:-0,1,2}" \
  baseline=true references=true align_steps=3000 align_batch_size=32 reference_steps=3300 pretrain_steps=600 eval_episodes=50 \
  model.backbone.patch_size=8 recon_weight=0.5 "$@" || status=1
"$py" -m fvla_rl.cli ablation-table "${SWEEP_ROOT:-sweeps}/$name" --table gating --out "${SWEEP_ROOT:-sweeps}/$name" || status=1
echo "[long] table: ${SWEEP_ROOT:-sweeps}/$name/ablation.md"
exit "$status"
