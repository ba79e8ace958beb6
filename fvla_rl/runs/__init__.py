"""Run directories, checkpoints with exact resume, and logging: the one place every training stage uses.

<root>/<stage>/<name>/
    config.json        the resolved stage config (written once; a resume with another config is refused)
    git.json           revision and dirty flag of the code that started the run
    machine.json       the CPU (and the kernels torch picked for it), torch threads and version, GPU that started it
    normalizer.json    the action/proprio statistics the run trains with (if the stage has them)
    metrics.jsonl      one JSON object per logged step (truncated to the checkpoint on resume)
    plots/*.png        curves of metrics.jsonl, grouped by prefix
    model_best/ + best.json   the best policy by closed-loop success so far (align's eval_every,
                              :mod:`fvla_rl.runs.best`)
    checkpoints/step-XXXXXXXX/   state.pt (optimizer, scheduler, step, RNG, sampler) + model directories
    checkpoints/latest.json      the last complete checkpoint (the commit point of a checkpoint)
    wandb/ | csv/      the TorchRL logger's files (wandb offline by default)
    .hydra/<date>_<time>/   Hydra's record of each invocation (config.yaml, hydra.yaml, overrides.yaml) and
    <stage>.log        the job's log (fvla_rl/config.py: hydra.run.dir is the run directory)
    .lock              held by the one process that writes the run
"""

from fvla_rl.runs.checkpoint import Checkpoint, NonFiniteLossError, check_finite, load_checkpoint, save_checkpoint
from fvla_rl.runs.rundir import RunDir, RunError

__all__ = [
    "Checkpoint",
    "NonFiniteLossError",
    "RunDir",
    "RunError",
    "check_finite",
    "load_checkpoint",
    "save_checkpoint",
]
