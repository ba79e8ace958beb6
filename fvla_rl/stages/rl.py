"""Stage `rl`: PPO fine-tuning of a post-trained student on a ManiSkill task (docs/stages/rl.md).

    policy (align's model/: student + normaliser)
      -> RLActor: the student, a stochastic head on its action head (Gaussian OFT / flow-noise chain), a value
         head on its detached last-layer states (fvla_rl.models.stochastic)
      -> Ray workers (TorchRL RayCollector), each owning a macro-step env (fvla_rl.envs.chunks): one step = one
         executed chunk of k actions, reward = the chunk's discounted return, weights pushed after every update
      -> learner: score the batch (values, recomputed log-probs), macro-step GAE (gamma^n bootstrap), TorchRL's
         ClipPPOLoss over minibatches for a few epochs (+ optional KL anchor to the initial policy)
      -> closed-loop evaluation (the `evaluate` stage's episodes) before and after, on held-out seeds

Run (defaults in ``conf/rl.yaml``)::

    fvla rl policy=runs/align/default/model task=PushCube iterations=20 workers=2
    launchers/rl.sh 4 policy=... ray_address=auto            # 4 workers on an existing Ray cluster

Writes ``runs/rl/<name>/``: metrics (rollout/return, rollout/success_rate, train/clip_fraction, train/kl_approx,
train/explained_variance, train/sigma, train/entropy, time/env_frames_per_s, time/collect_s, ...), plots,
checkpoints (every ``checkpoint_every`` iterations: the actor with its noise scale and value head, optimiser,
RNGs), ``eval_before.json`` / ``eval_after.json``, ``eval_gain.json`` (per task the change in points and Fisher's
exact p on the same seeds), and ``model/``: the fine-tuned student with its normaliser,
which `evaluate` loads.

Per-head defaults: ``lr``, ``clip_epsilon`` and ``init_std`` left null take the head's value from
:data:`HEAD_DEFAULTS` (:func:`head_settings`; the head is read from the policy directory); a value on the command
line wins. The noise scale (log sigma / log std) has its own optimiser group (``sigma_lr``, no weight decay), and
the actor's and the critic's gradients are clipped separately (each to ``grad_clip``).

Seeds: each Ray worker's sampling noise comes from its own generator seeded by (seed, worker, the iteration the
run (re)started at) (:func:`noise_seed`), its scenes from (seed, worker, that iteration) too, and the minibatch
order from a checkpointed generator: the same command repeated collects the same first batch and, in sync mode
on the CPU simulator, the same run.

Structure (as TorchRL's PPO recipes): :func:`make_task`, :func:`load_actor`, :func:`make_state` (the learner's
:class:`RLState`), :func:`make_collector`, then :func:`train_iteration` per iteration (collect,
:func:`compute_advantages`, :func:`ppo_update` over replay-buffer minibatches, :func:`push_weights`), with
:func:`evaluate` before and after; :func:`rl` is the driver.

Resume: the same command continues from the last checkpoint with the learner's state exactly as saved (weights,
value statistics, optimiser, RNGs, the minibatch generator, policy version, counters). The simulators' mid-episode
states and the workers' noise generators are not saved: the fresh workers start fresh episodes and noise streams,
seeded from (seed, worker, the resumed iteration), so a resumed run is reproducible (repeating the resume repeats
it) but its batches after the resume are not those of an uninterrupted run.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from fvla_rl.collectors.evaluation import TEST_SEED

log = logging.getLogger(__name__)

# the workers' first scene seeds: disjoint from the store's (0..), evaluate's and align's validation seeds
RL_SEED = 300_000


@dataclass
class RLConfig:
    # a student model directory (align's model/; default: the README pipeline's)
    policy: str = "runs/pipeline/align/jvpm/model"
    # the student's training store: resolution and the seeds evaluation must avoid
    store: str | None = "runs/pipeline/store"
    task: str = "PushCube"
    name: str = "default"  # the run directory is <run_root>/rl/<name>
    run_root: str = "runs"
    experiment: str = "default"  # the wandb group
    iterations: int = 10  # collect -> learn -> push weights
    workers: int = 2  # Ray workers, one ManiSkill env each
    # macro-steps (chunks) per iteration over all workers (a multiple of workers): 128 chunks of k = 8 are ~1000 env
    # steps, ~1 min on 2 cores; 32 gave the critic too few samples to learn the return (negative explained variance)
    frames_per_batch: int = 128
    execute_steps: int = 8  # k: env steps of each chunk the env runs before the policy acts again
    # normalized_dense (ManiSkill's shaped reward in [0, 1] per step) | sparse (success)
    reward: str = "normalized_dense"
    # added to the reward of the env step that succeeds; null: 1 / (1 - gamma) (envs/chunks.py SuccessBonus: with
    # terminate-on-success the shaped reward alone paid PPO for lingering near the goal: docs/results.md); 0: none
    success_bonus: float | None = None
    # episode limit in env steps, for training and both evaluations; None: the imitation limit
    max_steps: int | None = None
    resolution: int | None = None  # None: the store's
    gamma: float = 0.99  # per env step; a chunk of n steps bootstraps with gamma^n
    lmbda: float = 0.95  # GAE lambda over macro-steps
    epochs: int = 4
    minibatch_size: int = 32  # drawn without replacement: every chunk once per epoch
    lr: float | None = None  # the actor (student, head); null: the head's HEAD_DEFAULTS value
    # the noise scale's own group (log sigma / log std, no weight decay): at the actor's lr it never moved
    sigma_lr: float = 1e-3
    critic_lr: float = 3e-4
    weight_decay: float = 0.0
    grad_clip: float = 1.0  # max gradient norm, applied to the actor's and the critic's gradients separately
    clip_epsilon: float | None = None  # PPO's clip range; null: the head's HEAD_DEFAULTS value
    entropy_coef: float = 0.0
    critic_coef: float = 0.5
    kl_coef: float = 0.0  # > 0: KL anchor to the initial policy (k3 estimator; loads a frozen copy)
    # initial std of the Gaussian (OFT) / noise scale per denoising step (flow), normalised units; null: HEAD_DEFAULTS
    init_std: float | None = None
    value_norm: bool = True  # the critic learns normalised value targets (running mean / std, PopArt-style)
    critic_warmup: int = 3  # first iterations train only the critic (the policy stays the initial one)
    train_backbone: bool = True  # false: the VLM is frozen, the head, noise scale and critic train
    sync: bool = True  # true: every batch is collected with the latest weights; false: async (stale batches counted)
    num_envs: int = 1  # > 1: ManiSkill's batched GPU env in this process instead of Ray workers (CUDA only)
    eval_episodes: int = 10  # closed-loop evaluation before and after, per task; 0: off
    eval_seed: int = TEST_SEED
    eval_workers: int = 2
    # the envs (training and evaluation) render as the store records; true: run on a store rendered on a GPU on a
    # machine without CUDA anyway (other pixels than the student was trained on), as evaluate's
    allow_render_mismatch: bool = False
    checkpoint_every: int = 5
    seed: int = 0
    threads: int = 1
    device: str = "auto"
    logger: str = "wandb"
    wandb_mode: str = "offline"
    progress: bool = True
    tags: list[str] = field(default_factory=list)
    ray_address: str | None = None

    def __post_init__(self):
        if self.reward not in ("normalized_dense", "sparse"):
            raise ValueError(f"reward must be normalized_dense or sparse, got {self.reward!r}")
        if self.success_bonus is not None and self.success_bonus < 0:
            raise ValueError(f"success_bonus must be >= 0 (null: 1 / (1 - gamma)), got {self.success_bonus}")
        if self.success_bonus is None and self.gamma >= 1:
            raise ValueError(
                "success_bonus=null is 1 / (1 - gamma), which needs gamma < 1: give success_bonus=B (or 0)"
            )
        if (
            min(
                self.iterations,
                self.workers,
                self.frames_per_batch,
                self.execute_steps,
                self.epochs,
                self.minibatch_size,
                self.checkpoint_every,
                self.num_envs,
            )
            < 1
        ):
            raise ValueError(
                "iterations, workers, frames_per_batch, execute_steps, epochs, minibatch_size, checkpoint_every "
                "and num_envs must be >= 1"
            )
        if self.frames_per_batch % (self.num_envs if self.num_envs > 1 else self.workers):
            raise ValueError(
                f"frames_per_batch={self.frames_per_batch} must be a multiple of the workers ({self.workers}) "
                f"or of num_envs ({self.num_envs}) so that every worker collects the same number of chunks"
            )
        if not 0 < self.gamma <= 1 or not 0 <= self.lmbda <= 1:
            raise ValueError("gamma must be in (0, 1] and lmbda in [0, 1]")
        if (
            any(v is not None and v <= 0 for v in (self.lr, self.init_std, self.clip_epsilon))
            or min(self.sigma_lr, self.critic_lr) <= 0
        ):
            raise ValueError(
                "lr, sigma_lr, critic_lr, init_std and clip_epsilon must be > 0 (lr, init_std, clip_epsilon: or "
                "null for the head's default)"
            )
        if min(self.entropy_coef, self.critic_coef, self.kl_coef, self.critic_warmup) < 0:
            raise ValueError("entropy_coef, critic_coef, kl_coef and critic_warmup must be >= 0")
        if self.eval_episodes < 0 or self.eval_workers < 0:
            raise ValueError("eval_episodes and eval_workers must be >= 0")


@dataclass(frozen=True)
class HeadSettings:
    """The per-head PPO settings a run uses (:func:`head_settings`)."""

    lr: float
    clip_epsilon: float
    init_std: float


#: The defaults of ``lr``, ``clip_epsilon`` and ``init_std`` per action head, for the fields a config leaves null.
#: Starting points for the measured run (the issue's clip fraction 0.1-0.3), not tuned values:
#: - oft: the Gaussian's k*A terms are an exact density; PPO's usual clip 0.2 (RLinf's OpenVLA-OFT: 0.2 / 0.28).
#: - flow: a smaller clip, as ReinFlow advises for chain likelihoods and piRL's flow-noise ManiSkill run uses
#:   (0.15), and half OFT's lr (piRL: 7.9e-6): a weight change moves all S velocity calls of the chain. sigma 0.05
#:   per denoising step: S = 4 independent steps give the executed action a noise of about sigma * sqrt(S) = 0.1,
#:   the OFT Gaussian's std.
HEAD_DEFAULTS: dict[str, HeadSettings] = {
    "oft": HeadSettings(lr=1e-5, clip_epsilon=0.2, init_std=0.1),
    "flow": HeadSettings(lr=5e-6, clip_epsilon=0.15, init_std=0.05),
}


def policy_head(policy_dir) -> str:
    """The action head kind (``oft`` / ``flow``) of a student model directory."""
    from fvla_rl.models.checkpoint import read_config

    return read_config(policy_dir, "student")["config"]["student"]["head"]["kind"]


def head_settings(cfg: "RLConfig", head: str) -> HeadSettings:
    """``lr``, ``clip_epsilon``, ``init_std``: the config's where set, else ``HEAD_DEFAULTS[head]``. Resolved once
    per process, logged, never written back into the config."""
    default = HEAD_DEFAULTS[head]
    return HeadSettings(
        **{
            f: getattr(default, f) if getattr(cfg, f) is None else float(getattr(cfg, f))
            for f in ("lr", "clip_epsilon", "init_std")
        }
    )


def noise_seed(seed: int, worker: int, iteration: int) -> int:
    """The seed of ``worker``'s sampling generator in a run of ``seed`` (re)started after ``iteration`` iterations
    (0 for a fresh run): distinct per worker and per resume point."""
    import numpy as np

    return (
        int(np.random.SeedSequence([RL_SEED, seed % 2**63, worker, iteration]).generate_state(2).view(np.uint64)[0])
        >> 1
    )


def make_optimizer(actor, cfg: "RLConfig", settings: HeadSettings):
    """AdamW over three groups, ``(optimizer, clip_groups)``: the actor (student and head) at ``settings.lr``, the
    noise scale at ``sigma_lr`` without weight decay (decay would pull log sigma to 0, i.e. sigma to 1), the critic
    at ``critic_lr``. ``clip_groups``: ``{"actor": ..., "critic": ...}``, the parameters clipped together
    (the noise scale with the actor) for :func:`fvla_rl.runs.train.train_step`."""
    scale = actor.stochastic.log_scale
    critic = list(actor.value.parameters())
    skip = {id(scale)} | {id(p) for p in critic}
    student = [p for p in actor.parameters() if p.requires_grad and id(p) not in skip]
    opt = torch.optim.AdamW(
        [
            {"name": "actor", "params": student, "lr": settings.lr, "weight_decay": cfg.weight_decay},
            {"name": "sigma", "params": [scale], "lr": cfg.sigma_lr, "weight_decay": 0.0},
            {"name": "critic", "params": critic, "lr": cfg.critic_lr, "weight_decay": cfg.weight_decay},
        ]
    )
    return opt, {"actor": student + [scale], "critic": critic}


@dataclass
class RLResult:
    run_dir: Path
    model_dir: Path
    final: dict
    before: dict | None
    after: dict | None

    @property
    def objective(self) -> float | None:
        """Success after fine-tuning (what a sweep of this stage maximises)."""
        return None if self.after is None else self.after["overall"]["success_rate"]


class _ActorCheckpoint(torch.nn.Module):
    """The actor in a run checkpoint: every trained tensor (student, noise scale, value head) in the model format."""

    KIND = "rl_actor"

    def __init__(self, actor):
        super().__init__()
        self.actor = actor

    def save_pretrained(self, directory):
        from fvla_rl.models.checkpoint import save_model

        return save_model(directory, self.KIND, {"execute_steps": self.actor.stochastic.execute_steps}, self)


def load_actor(cfg: RLConfig, task: str):
    """The actor to fine-tune from ``cfg.policy``, with a clear error for a directory that holds no student."""
    from fvla_rl.models.checkpoint import CheckpointError, read_config
    from fvla_rl.models.stochastic import RLActor

    kind = read_config(cfg.policy).get("kind")
    if kind != "student":
        raise CheckpointError(
            f"{cfg.policy} holds a {kind!r} model; RL fine-tunes a student VLA with an action head "
            "(the `align` stage's model/ directory, e.g. runs/align/default/model): run `fvla align` first"
        )
    init_std = head_settings(cfg, policy_head(cfg.policy)).init_std
    return RLActor.from_policy_dir(cfg.policy, cfg.execute_steps, init_std, task=task)


def worker_actor(cfg: RLConfig, task: str, worker: int, iteration: int):
    """A Ray worker's actor (:func:`load_actor`, built in the worker) sampling from its own generator, seeded by
    :func:`noise_seed` (seed, worker, the iteration the run (re)started at)."""
    actor = load_actor(cfg, task)
    actor.generator = torch.Generator().manual_seed(noise_seed(cfg.seed, worker, iteration))
    return actor


@dataclass(frozen=True)
class TaskSetup:
    """What the chunk envs and both evaluations share (:func:`make_task`): the canonical task, one episode limit, the
    frame size, and how to render (the store's record)."""

    task: str
    limit: int
    resolution: int
    render: dict
    store: object  # the student's training EpisodeStore (the seeds evaluation must avoid), or None


@dataclass
class RLState:
    """The learner's state: what an iteration updates and a checkpoint holds.

    The critic (``actor.value``) and its value statistics (PopArt-style target mean / std) live inside the actor and
    are saved with it. A checkpoint stores the actor under ``actor`` (:meth:`models`), the optimiser and scheduler, the
    minibatch generator under ``minibatch`` (:meth:`generators`), the global RNGs, and :meth:`counters` as
    ``extra["rl"]``: the layout every run of this stage has written, so older run directories resume."""

    actor: torch.nn.Module  # fvla_rl.models.stochastic.RLActor
    optimizer: torch.optim.Optimizer
    scheduler: object
    clip_groups: dict  # {"actor": params, "critic": params}, each clipped to grad_clip on its own
    minibatches: torch.Generator  # the replay buffer's sampler draws every epoch's order from it
    device: torch.device
    policy_version: int = 0  # weight pushes so far: 1 after the push before the first batch
    stale_batches: int = 0  # batches collected with older weights than the learner's (async)
    env_frames: int = 0
    episodes: int = 0
    # not checkpointed: the policy version this process started from (its fresh workers count their pushes from 0),
    # and the last checkpoint written (named when a non-finite loss stops the run)
    resumed_version: int = 0
    last_checkpoint: int | None = None

    COUNTERS = ("policy_version", "stale_batches", "env_frames", "episodes")

    def models(self) -> dict:
        return {"actor": _ActorCheckpoint(self.actor)}

    def generators(self) -> dict:
        return {"minibatch": self.minibatches}

    def counters(self) -> dict:
        return {name: getattr(self, name) for name in self.COUNTERS}

    def load_counters(self, counters: dict) -> None:
        for name in self.COUNTERS:
            setattr(self, name, counters[name])

    def resume(self, checkpoints, start: int) -> None:
        """After :func:`~fvla_rl.runs.train.open_run` restored the weights, optimiser and generators of step ``start``
        (0: a fresh run): the counters, from the same checkpoint."""
        from fvla_rl.runs.checkpoint import load_checkpoint

        if start:
            self.load_counters(load_checkpoint(checkpoints).state["extra"]["rl"])
        self.resumed_version, self.last_checkpoint = self.policy_version, start or None

    def save(self, checkpoints, iteration: int) -> None:
        from fvla_rl.runs import save_checkpoint

        save_checkpoint(
            checkpoints,
            iteration,
            self.models(),
            self.optimizer,
            self.scheduler,
            self.generators(),
            extra={"rl": self.counters()},
        )
        self.last_checkpoint = iteration


def make_task(cfg: RLConfig) -> TaskSetup:
    """The task, its episode limit (``max_steps`` or the imitation limit: one for training and both evaluations),
    the resolution and render settings (the store's unless given); refuses a missing resolution and a GPU-rendered
    store on a machine without CUDA."""
    from fvla_rl.collectors.evaluation import store_render
    from fvla_rl.data.store import EpisodeStore
    from fvla_rl.envs.maniskill import canonical_task, imitation_limit

    task = canonical_task(cfg.task)
    limit = cfg.max_steps or imitation_limit(task)
    store = EpisodeStore.open(cfg.store) if cfg.store else None
    resolution = cfg.resolution or (store.meta.resolution if store else None)
    if resolution is None:
        raise ValueError("pass resolution=... (the student's training frame size) or store=...")
    render = store_render(store, cfg.allow_render_mismatch)  # {} without a store or a record: this machine's defaults
    return TaskSetup(task, limit, resolution, render, store)


def eval_seeds(cfg: RLConfig, setup: TaskSetup) -> dict | None:
    """The held-out seeds of both evaluations (None: ``eval_episodes=0``), refused if the training store holds one."""
    from fvla_rl.collectors.evaluation import check_seeds_unused, seed_range

    seeds = seed_range([setup.task], cfg.eval_seed, cfg.eval_episodes) if cfg.eval_episodes else None
    if seeds and setup.store is not None:
        check_seeds_unused(setup.store, seeds, "choose another eval_seed=... (evaluate's test seeds start at 100000)")
    return seeds


def make_state(cfg: RLConfig, actor, settings: HeadSettings, device: torch.device) -> RLState:
    """A fresh learner around ``actor``: the backbone frozen unless ``train_backbone``, the optimiser
    (:func:`make_optimizer`), a constant scheduler and the minibatch generator seeded by ``seed``."""
    if not cfg.train_backbone:
        actor.student.backbone.requires_grad_(False)
    opt, clip_groups = make_optimizer(actor, cfg, settings)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda _: 1.0)  # constant: what the checkpoint format expects
    minibatches = torch.Generator(device=device).manual_seed(cfg.seed)
    return RLState(actor, opt, sched, clip_groups, minibatches, device)


def evaluate(cfg: RLConfig, setup: TaskSetup, seeds: dict, run_dir: Path, policy_dir, which: str) -> dict:
    """Closed-loop evaluation of ``policy_dir`` on the held-out ``seeds`` (as `fvla evaluate`), written to
    ``eval_<which>.json``; a resumed run reads that file instead of evaluating twice."""
    from fvla_rl.atomic import atomic_write_json
    from fvla_rl.collectors.evaluation import PolicyEvaluator

    path = run_dir / f"eval_{which}.json"
    if path.exists():
        import json

        return json.loads(path.read_text())
    with PolicyEvaluator(
        seeds, setup.resolution, cfg.eval_workers, cfg.execute_steps, setup.limit, cfg.ray_address, **setup.render
    ) as evaluator:
        results = evaluator(policy_dir, progress=cfg.progress, desc=f"evaluate {which}")
    atomic_write_json(path, {"policy": str(policy_dir), **results})
    return results


def make_collector(cfg: RLConfig, setup: TaskSetup, actor, start: int, device: torch.device):
    """The batches' source for iterations ``start + 1 ..``: ``workers`` Ray workers (a chunk env and an actor built
    from the policy directory each; :func:`worker_actor`), or with ``num_envs > 1`` one TorchRL ``Collector`` on
    ManiSkill's batched GPU env in this process, acting with ``actor``. Either tracks the policy version of every
    frame; the weights come from :func:`push_weights`."""
    import functools

    from fvla_rl.envs.chunks import make_chunk_env, success_bonus

    # the store's camera model; its renderer too for the one-env workers (ManiSkill's batched GPU env, num_envs > 1,
    # keeps its GPU renderer: CPU rendering of a GPU sim is not a combination run here)
    env_render = (
        dict(setup.render) if cfg.num_envs == 1 else {"lite_wrist_camera": setup.render.get("lite_wrist_camera")}
    )
    env_kwargs = dict(
        execute_steps=cfg.execute_steps,
        gamma=cfg.gamma,
        reward_mode=cfg.reward,
        bonus=success_bonus(cfg.gamma) if cfg.success_bonus is None else cfg.success_bonus,
        resolution=setup.resolution,
        max_episode_steps=setup.limit,
        **env_render,
    )
    scene_seed = RL_SEED + 10_000 * cfg.seed + start * max(cfg.workers, cfg.num_envs)
    total_frames = cfg.frames_per_batch * (cfg.iterations - start)
    if cfg.num_envs > 1:
        from torchrl.collectors import Collector

        actor.generator = torch.Generator(device=device).manual_seed(noise_seed(cfg.seed, 0, start))
        env = make_chunk_env(setup.task, num_envs=cfg.num_envs, device=str(device), seed=scene_seed, **env_kwargs)
        return Collector(
            env,
            actor,
            frames_per_batch=cfg.frames_per_batch,
            total_frames=total_frames,
            trust_policy=True,
            track_policy_version=True,
        )
    from fvla_rl.collectors.rollouts import make_ray_collector

    env_fns = [
        functools.partial(make_chunk_env, setup.task, seed=scene_seed + w, **env_kwargs) for w in range(cfg.workers)
    ]
    # each worker builds its actor from the policy directory (as evaluation's workers do), with its own seeded noise
    # generator; the weights come next
    factories = [functools.partial(worker_actor, cfg, setup.task, w, start) for w in range(cfg.workers)]
    return make_ray_collector(
        env_fns,
        policy_factory=factories,
        frames_per_batch=cfg.frames_per_batch,
        sync=cfg.sync,
        total_frames=total_frames,
        ray_address=cfg.ray_address,
        track_policy_version=True,
        trust_policy=True,
    )


def push_weights(state: RLState, collector, cfg: RLConfig) -> None:
    """The learner's weights to every worker (the Ray workers take them on the CPU); one more policy version."""
    from tensordict import TensorDict

    weights = TensorDict.from_module(state.actor).data
    collector.update_policy_weights_(weights if state.device.type == "cpu" or cfg.num_envs > 1 else weights.to("cpu"))
    state.policy_version += 1


def batch_policy_version(state: RLState, batch, cfg: RLConfig) -> int:
    """The learner's policy version of the oldest weights that acted in ``batch``."""
    from fvla_rl import keys

    # a Ray worker's PolicyVersion counts the pushes after its first (RayCollector's initial weight sync does not bump
    # it; the local GPU-env Collector counts every push), from 0 again for the fresh workers of a resumed run: shifted
    # to the learner's count
    return int(batch.get(keys.POLICY_VERSION).min()) + (0 if cfg.num_envs > 1 else 1) + state.resumed_version


def compute_advantages(state: RLState, batch, executed: torch.Tensor, cfg: RLConfig, reference=None) -> dict:
    """Score ``batch [W, T]`` with the weights that collected it (sync), add the macro-step GAE advantages
    (standardised over the whole batch) and value targets, and move the critic's target statistics to them:
    ``{"logprob_gap", "explained_variance", "advantage_std", ...}``."""
    from fvla_rl import keys
    from fvla_rl.objectives.ppo import add_advantages, score_batch

    # every log-prob scores the steps each macro-step ran
    scored = score_batch(state.actor, batch, cfg.minibatch_size, reference, executed=executed)
    stats = add_advantages(batch, executed, cfg.gamma, cfg.lmbda, cfg.execute_steps, normalize=True)
    if cfg.value_norm:  # the critic's units follow this batch's targets too (its outputs are preserved)
        state.actor.value.update_target_stats(batch[keys.VALUE_TARGET])
    return {**scored, **stats}


def ppo_update(state: RLState, batch, loss_fn, cfg: RLConfig, iteration: int, actor_loss: bool = True) -> dict:
    """``epochs`` passes over ``batch`` (scored, with advantages) in minibatches drawn without replacement, one
    optimiser step each (:func:`fvla_rl.runs.train.train_step`, the actor's and the critic's gradients clipped
    apart); ``actor_loss=False``: the critic alone (warm-up). The ``train/*`` terms averaged over the steps."""
    import functools

    from fvla_rl import keys
    from fvla_rl.objectives.ppo import minibatch_buffer
    from fvla_rl.runs.train import train_step

    flat = batch.reshape(-1).exclude(keys.NEXT)
    loss = functools.partial(loss_fn, actor_loss=actor_loss)
    # advantages are computed once per batch, so one extend serves every epoch; a fresh buffer per batch (its feature
    # length may change), drawing from the checkpointed generator
    buffer = minibatch_buffer(flat.numel(), cfg.minibatch_size, state.minibatches, state.device)
    buffer.extend(flat)
    outs = []
    for _ in range(cfg.epochs):
        for mb in buffer:  # one pass: every chunk once
            out, total, norms = train_step(
                loss,
                [mb],
                state.optimizer,
                state.scheduler,
                state.clip_groups,
                cfg.grad_clip,
                iteration,
                state.last_checkpoint,
            )
            outs.append(
                {
                    **{name: float(v) for name, v in out.items()},
                    "loss": float(total),
                    **{f"grad_norm_{name}": float(v) for name, v in norms.items()},
                }
            )
    return {f"train/{name}": sum(o[name] for o in outs) / len(outs) for name in outs[0]}


def rollout_metrics(batch) -> dict:
    """The batch's finished episodes (return, success, length in env steps; absent when none finished), their
    count and the mean chunk reward."""
    from fvla_rl import keys

    nxt = batch[keys.NEXT]
    done = nxt[keys.DONE].squeeze(-1).bool()
    metrics = {}
    if done.any():
        metrics.update(
            {
                "rollout/return": float(nxt[keys.EPISODE_REWARD][done].mean()),
                "rollout/success_rate": float(nxt[keys.SUCCESS][done].float().mean()),
                "rollout/episode_length": float(nxt[keys.STEP_COUNT][done].float().mean()),
            }
        )
    metrics.update({"rollout/episodes": int(done.sum()), "rollout/chunk_reward": float(nxt[keys.REWARD].mean())})
    return metrics


def train_iteration(
    cfg: RLConfig, state: RLState, loss_fn, reference, batches, collector, settings: HeadSettings, iteration: int
) -> dict:
    """Iteration ``iteration``: collect one batch from ``batches``, learn on it, push the new weights; its metrics."""
    from fvla_rl.envs.chunks import executed_steps

    t0 = time.perf_counter()
    batch = next(batches).to(state.device)
    if batch.ndim == 1:  # async collection yields one worker's [T] row: as [1, T], scored and learned on in place
        batch = batch.unsqueeze(0)
    t_collect = time.perf_counter() - t0
    executed = executed_steps(batch, cfg.execute_steps)
    acted = batch_policy_version(state, batch, cfg)
    state.stale_batches += int(acted < state.policy_version)
    t1 = time.perf_counter()
    state.actor.eval()  # the workers' forward (the student has no dropout; eval mode keeps it so)
    scored = compute_advantages(state, batch, executed, cfg, reference)
    actor_loss = iteration > cfg.critic_warmup
    train = ppo_update(state, batch, loss_fn, cfg, iteration, actor_loss)
    t_learn = time.perf_counter() - t1
    t2 = time.perf_counter()
    push_weights(state, collector, cfg)
    t_sync = time.perf_counter() - t2
    rollout = rollout_metrics(batch)
    frames = int(executed.sum())
    state.env_frames += frames
    state.episodes += rollout["rollout/episodes"]
    wall = time.perf_counter() - t0
    return {
        **train,
        **rollout,
        "rl/policy_version": state.policy_version,
        "rl/batch_policy_version": acted,
        "rl/stale_batches": state.stale_batches,
        "rl/logprob_gap": scored["logprob_gap"],
        "train/sigma": state.actor.stochastic.noise_scale(),
        "train/lr": settings.lr,
        "train/sigma_lr": cfg.sigma_lr,
        "train/clip_epsilon": settings.clip_epsilon,
        "rl/explained_variance": scored["explained_variance"],
        "rl/advantage_std": scored["advantage_std"],
        "rl/value_mean": float(state.actor.value.target_mean),
        "rl/value_std": float(state.actor.value.target_std),
        "rl/actor_updates": int(actor_loss),
        "time/collect_s": t_collect,
        "time/learn_s": t_learn,
        "time/sync_s": t_sync,
        "time/env_frames_per_s": frames / wall,
        "time/env_frames": state.env_frames,
    }


def rl(cfg: RLConfig) -> RLResult:
    """The stage: the ``make_*`` calls, the evaluation before, ``iterations`` of :func:`train_iteration`, ``model/``
    and the evaluation after. Not :func:`fvla_rl.runs.train.fit`: an iteration is a collected batch used for several
    epochs of minibatch steps, which fit's one sampled batch per step and validation losses do not describe; the
    stage shares its pieces instead (``open_run``, ``train_step``, the checkpoint writer)."""
    from tqdm.auto import tqdm

    from fvla_rl.atomic import atomic_write_json
    from fvla_rl.collectors.evaluation import compare_results, eval_metrics, format_comparison, format_results
    from fvla_rl.models.checkpoint import read_config
    from fvla_rl.models.normalizer import normalizer_from_extra
    from fvla_rl.models.policy import FutureVLAPolicy
    from fvla_rl.objectives.ppo import ChunkPPOLoss
    from fvla_rl.runs.distributed import Ranks
    from fvla_rl.runs.plots import plot_metrics
    from fvla_rl.runs.train import open_run, setup_device

    # --- 1. task, actor, learner (all checked before any worker starts)
    device = setup_device(cfg)
    if cfg.num_envs > 1 and device.type != "cuda":
        raise ValueError(
            f"num_envs={cfg.num_envs} runs ManiSkill's batched GPU env, which needs CUDA; on the CPU use "
            "num_envs=1 and workers=N (one Ray worker per env)"
        )
    setup = make_task(cfg)
    actor = load_actor(cfg, setup.task).to(device)
    settings = head_settings(cfg, policy_head(cfg.policy))
    log.info(
        "rl: %s head, lr %g, clip_epsilon %g, init_std %g, sigma_lr %g",
        policy_head(cfg.policy),
        settings.lr,
        settings.clip_epsilon,
        settings.init_std,
        cfg.sigma_lr,
    )
    normalizers = normalizer_from_extra(read_config(cfg.policy, "student")["extra"])  # every store's, for model/
    # loaded after the actor: both draw their fresh value heads from the seeded global RNG, in this order
    reference = load_actor(cfg, setup.task).to(device).requires_grad_(False) if cfg.kl_coef > 0 else None
    seeds = eval_seeds(cfg, setup)
    state = make_state(cfg, actor, settings, device)
    loss_fn = ChunkPPOLoss(actor, settings.clip_epsilon, cfg.entropy_coef, cfg.critic_coef, cfg.kl_coef)
    run, start, logger = open_run(
        "rl",
        cfg,
        Ranks(),
        state.models(),
        state.optimizer,
        state.scheduler,
        state.generators(),
        {"eval_seeds.json": seeds or {}},
    )
    state.resume(run.checkpoints, start)

    # --- 2. evaluation before, then the workers (Ray gets CPUs for the larger of the two groups)
    if cfg.num_envs == 1:
        from fvla_rl.collectors.pool import init_ray

        init_ray(num_cpus=max(cfg.workers, cfg.eval_workers), address=cfg.ray_address)
    before = evaluate(cfg, setup, seeds, run.path, cfg.policy, "before") if seeds else None
    if before is not None and not start:
        logger.log(eval_metrics(before), 0)
    collector = make_collector(cfg, setup, actor, start, device)

    # --- 3. the loop: collect -> learn -> push weights, a checkpoint every checkpoint_every iterations and at the end
    final, after = {}, None
    model_dir = run.path / "model"
    try:
        bar = tqdm(
            total=cfg.iterations,
            initial=start,
            desc=f"rl {cfg.name}",
            unit="it",
            disable=not cfg.progress,
            dynamic_ncols=True,
        )
        try:
            push_weights(
                state, collector, cfg
            )  # the driver's weights (a resumed run's, the value head's init) before any batch
            batches = iter(collector)
            for it in range(start + 1, cfg.iterations + 1):
                final = train_iteration(cfg, state, loss_fn, reference, batches, collector, settings, it)
                logger.log(final, it)
                bar.set_postfix(
                    ret=f"{final.get('rollout/return', float('nan')):.2f}", fps=f"{final['time/env_frames_per_s']:.1f}"
                )
                bar.update(1)
                if it % cfg.checkpoint_every == 0 or it == cfg.iterations:
                    state.save(run.checkpoints, it)
        finally:
            bar.close()
            collector.shutdown()  # before the evaluation's workers take the CPUs
        FutureVLAPolicy(actor.student, normalizers).save(model_dir)
        if seeds:
            after = evaluate(cfg, setup, seeds, run.path, model_dir, "after")
            gain = compare_results(before, after)
            atomic_write_json(run.path / "eval_gain.json", gain)
            logger.log(
                {
                    **eval_metrics(after),
                    "eval/gain_points": gain["overall"]["points"],
                    "eval/fisher_p": gain["overall"]["fisher_p"],
                },
                cfg.iterations,
            )
            print(
                f"before ({cfg.policy}):\n{format_results(before)}\nafter ({model_dir}):\n{format_results(after)}\n"
                f"gain on the same seeds:\n{format_comparison(gain)}"
            )
    finally:
        logger.close()
        plot_metrics(run.read_metrics(), run.path / "plots")
    run.close()
    print(
        f"rl {run.path}: {cfg.iterations} iterations, {state.env_frames} env steps, {state.episodes} episodes, "
        f"{state.stale_batches} stale batches; model {model_dir}"
    )
    return RLResult(run.path, model_dir, final, before, after)


SCHEMA = RLConfig  # what conf/rl.yaml is checked against (tests/test_config.py)


def main(argv: list[str] | None = None) -> None:
    from fvla_rl.config import run_stage

    run_stage("rl", rl, argv)


if __name__ == "__main__":
    main()
