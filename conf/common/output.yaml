# @package _global_
# Hydra's output, the same for every stage: each conf/<stage>.yaml lists this file in its defaults (before its _self_)
# and sets hydra.run.dir to the directory the run itself writes, so that a run has one output tree (fvla_rl/config.py).
hydra:
  # one record per invocation in <run dir>/.hydra/<date>_<time>/ (config.yaml, hydra.yaml, overrides.yaml): a resumed
  # run keeps the record of the invocation that started it; under torchrun only rank 0 writes one (null elsewhere).
  # A multirun trial's: <hydra.sweep.dir>/<job.num>/.hydra/<date>_<time>/.
  output_subdir: ${fvla.rank0:.hydra/${now:%Y-%m-%d_%H-%M-%S}}
  job:
    name: ${hydra.job.config_name}   # the job's log: <run dir>/<stage>.log, appended by every invocation
  callbacks:
    made_dirs:   # notes the directories Hydra creates for a run: one refused with a user error removes them again
      _target_: fvla_rl.config.MadeDirs
