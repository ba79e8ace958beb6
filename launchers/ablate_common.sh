# Sourced by launchers/ablate_*.sh (not run on its own): what every ablation launcher does the same way.
#
# Each launcher trains, on ONE shared store (collected and tokenized once, e.g. `fvla pipeline`'s runs/pipeline/store):
#   the base sweep   sweeps/<BASE_NAME>/   the pipeline at its defaults, x the training seeds: the wo/ JVPM student
#                                          (no future guidance: Tab. 5 (a)), the w/ JVPM student at the paper's
#                                          defaults (the full gated JVPM, lambda 1, first-frame target, 17 frames,
#                                          the 3D VAE over the clip: Tab. 5 (d) = Tab. 11 lambda 1 = Tab. 13 first =
#                                          Tab. 12 clip = Fig. 4's 17 frames = Fig. 5's horizon 17) and the reference
#                                          rows (demonstrator + reference CNN)
#   its variants     sweeps/<SWEEP_NAME>/  the table's other values only (and more sweeps where one multirun cannot
#                                          express the grid), x the seeds, baseline=false references=false: the w/
#                                          JVPM student of each variant
# then `fvla ablation-table` over them -> sweeps/<SWEEP_NAME>/ablation.{md,json} (a row is keyed by its trial's
# resolved settings, so the default row comes from the base sweep whichever table reads it). Every trial is a
# `fvla pipeline` through launchers/sweep.sh (Hydra multirun, basic launcher: a pipeline trial starts its own Ray
# evaluation workers) and is evaluated on the same held-out test seeds (evaluate's 100000..), whatever its training
# seed.
#
# Environment: SEEDS (training seeds, default 0,1,2), SWEEP_NAME (default: the table's name), BASE_NAME (default
# <SWEEP_NAME>_base; give every launcher the same one, e.g. BASE_NAME=ablate_base, to train the base, and with it the
# default row of every table, once for all tables on one store: a later launcher finds its trials finished with the
# same settings and reuses them),
# SWEEP_ROOT (default sweeps), FVLA_PYTHON (default .venv/bin/python). Further arguments are pipeline overrides for
# every trial (e.g. pretrain_steps=3000, or model=paper vae_path=DIR vlm_path=DIR); pick the seeds with SEEDS, not seed=.
#
# A rerun of the same command resumes: finished trials' stages are reused (the pipeline's stages.json), an interrupted
# training resumes from its checkpoint. A failed trial is reported in the table as a missing seed; the other trials go on.

ablate_setup() {  # ablate_setup TABLE STORE [overrides...]
  table=$1
  store=${2:?usage: launchers/ablate_$1.sh STORE [pipeline overrides...]  (a store with its tokenizer and latent cache)}
  shift 2
  overrides=("$@")
  py=${FVLA_PYTHON:-.venv/bin/python}
  seeds=${SEEDS:-0,1,2}
  name=${SWEEP_NAME:-$table}
  base=${BASE_NAME:-${name}_base}
  home=${SWEEP_ROOT:-sweeps}/$name
  sweeps=()
  failed=0
  if [ ! -d "$store/tokenizer" ]; then
    echo "error: $store has no tokenizer/ (fit it and its latent cache first: fvla tokenizer store=$store, or fvla pipeline)" >&2
    exit 2
  fi
}

override_value() {  # override_value KEY: the last KEY=value among the overrides (empty if none)
  local key=$1 value="" o
  for o in ${overrides[@]+"${overrides[@]}"}; do
    case "$o" in "$key="*) value=${o#*=} ;; esac
  done
  printf '%s' "$value"
}

ablate_cache() {  # ablate_cache HORIZON FRAMES|"" RECON_FRAME [ENCODING]: the store's latent cache of that clip strategy
  # The store's own tokenizer weights, loaded without fitting (preset=wan2.2 pretrained_path=<its compact VAE> is the
  # "load, fit nothing" path, and gives the same fingerprint as the pipeline's loader): `fvla tokenizer horizon=H`
  # alone would refit the compact VAE for that horizon, overwrite the weights every other variant's cache was built
  # with, and delete those caches. The paper's VAE is frozen and the same for every strategy; so are these weights.
  # An existing cache of the strategy is reused (seconds).
  local h=$1 f=$2 r=$3 e=${4:-clip}
  local tag="h${h}_f${f:-all}_${r}${4:+_$4}" stride
  local tok=(preset=wan2.2 "pretrained_path=$store/tokenizer/compact")
  if [ "$(override_value model)" = paper ]; then
    tok=(model=paper "pretrained_path=$(override_value vae_path)")  # the Wan2.2 VAE, as the pipeline's pretrain reads it
  fi
  stride=$(override_value window_stride)
  echo "[ablate] latent cache of horizon=$h frames=${f:-all} recon_frame=$r encoding=$e on $store"
  "$py" -m fvla_rl.stages.tokenizer "store=$store" "${tok[@]}" "horizon=$h" ${f:+"frames=$f"} "recon_frame=$r" \
    ${4:+"encoding=$4"} "cache_stride=${stride:-4}" probe=false "out=$store/tokenizer/ablate_$tag"
}

ablate_sweep() {  # ablate_sweep NAME [pipeline overrides...]: one multirun of pipeline trials x the seeds
  local sweep=$1
  shift
  sweeps+=("${SWEEP_ROOT:-sweeps}/$sweep")
  launchers/sweep.sh "$sweep" pipeline "store=$store" "seed=$seeds" "$@" ${overrides[@]+"${overrides[@]}"} || failed=1
}

ablate_base() {  # the pipeline at its defaults, per seed: the wo/ JVPM student (a), the default w/ JVPM row, references
  ablate_sweep "$base" baseline=true references=true
}

ablate_table() {  # the table over every sweep this launcher ran, beside the paper's numbers
  "$py" -m fvla_rl.cli ablation-table "${sweeps[@]}" --table "$table" --out "$home" || failed=1
  echo "[ablate] $table: trials under ${sweeps[*]}; table: $home/ablation.md (rerun: $py -m fvla_rl.cli ablation-table ${sweeps[*]} --table $table)"
  exit "$failed"
}
