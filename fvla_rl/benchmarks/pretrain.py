"""Pretrain stage throughput vs the bare training step, and the step's MFU, in one run.

1. A synthetic episode store at the preset's geometry (two 64x64 views for ``cpu``), its compact tokenizer
   and latent cache, made by the tokenizer stage's library function with ``steps=0`` (an unfitted VAE
   tokenizes at the same cost as a fitted one: the figures measure compute, not learning).
2. The real stage, :func:`fvla_rl.stages.pretrain.pretrain`, at its default cadence (log every 10 steps,
   validation on 4 held-out batches every 50, a checkpoint every 100 and at the end; wandb offline), reading
   the latent cache. Its loop is timed from the first batch it samples to the end of its last checkpoint,
   split into sampling / forward / backward+step / grad clip / metrics / logging / validation / checkpoint
   by the timing spans the training loop emits (:func:`fvla_rl.runs.train.fit`, :mod:`fvla_rl.spans`; the stage
   code is not changed). The time outside forward and
   backward+step is a second overhead figure, measured within the same steps and so immune to the load
   drifting between the stage and the bare step on a shared machine.
3. The bare step (:func:`fvla_rl.benchmarks.common.bare_step`, as ``fvla bench model`` times it): forward,
   backward, AdamW step of the same preset on one pre-sampled batch of the stage's batch shapes, no clipping,
   scheduler, metrics, logging, validation or checkpoints; timed before and after the stage (the mean is used).
   Stage overhead = 1 - stage samples/s / bare samples/s (target <= 10%).
4. MFU: FLOPs of the bare step (torch's FlopCounterMode, forward + backward) / its time, as a fraction of the
   FLOP/s of a plain matmul of the encoder MLP's size, ``[B*N, width] @ [width, mlp*width]``, timed in the same
   run (and of a 2048^3 matmul for scale).

On CUDA (``--device auto|cuda``) the bare step and the reference matmul run in bf16 (autocast / bf16 tensors);
``--model paper`` times the paper preset's bare step on a synthetic batch of its shapes (batch 256 by default;
the stage is skipped: it needs Wan2.2 weights and a 224x224 store).

    python -m fvla_rl.benchmarks.pretrain [--quick] [--batch 8] [--steps 300]
    python -m fvla_rl.benchmarks.pretrain --model paper --device cuda      # GPU: paper-preset step time and MFU

Last line: ``stage overhead = X.X% vs the bare step, Y.Y% from its own phases (target <= 10%), MFU = Z.Z% of a
similar-size matmul ...``.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import torch

from fvla_rl.benchmarks.common import bare_step, count_flops, matmul_flops_per_s, time_call
from fvla_rl.spans import Span, SpanRecorder

# backward, AdamW step, scheduler step and the finite-loss check (train_step less its forward and clipping)
STEP = "backward+step"
PHASES = ("sampling", "forward", STEP, "grad clip", "metrics", "logging", "validation", "checkpoint")


# the phase each span of the training loop (fvla_rl.runs.train.fit and train_step) is counted as
PHASE_OF_SPAN = {
    "sampling": "sampling",
    "forward": "forward",
    "train_step": STEP,
    "grad_clip": "grad clip",
    "step_metrics": "metrics",
    "log": "logging",
    "validation": "validation",
    "checkpoint": "checkpoint",
}


class LoopTimer(SpanRecorder):
    """Wall time of each phase of the stage's loop, from the spans the loop emits while the timer is active."""

    def __init__(self):
        super().__init__()
        self.calls: list[tuple[str, float, float]] = []  # (phase, start, end), in the order the spans end
        self.first_batch = self.last_batch = None

    def add(self, span: Span) -> None:
        phase = PHASE_OF_SPAN.get(span.name)
        if phase is None:
            return
        if phase == "sampling":
            self.last_batch = span.value
        elif phase == STEP and self.first_batch is None:
            self.first_batch = self.last_batch  # the batch of the loop's first step
        self.calls.append((phase, span.start, span.end))

    def loop(self) -> tuple[float, dict[str, float]]:
        """(loop wall seconds, seconds per phase): from the sample before the first optimizer step to the end of
        the last checkpoint; forward passes inside validation count as validation, the clipping inside an
        optimizer step as "grad clip" only."""
        first_step = next(i for i, (p, _, _) in enumerate(self.calls) if p == STEP)
        start = max(i for i in range(first_step) if self.calls[i][0] == "sampling")
        calls = self.calls[start:]
        t0 = calls[0][1]
        t1 = max(e for p, _, e in calls if p == "checkpoint")
        spans = {parent: [(s, e) for p, s, e in calls if p == parent] for parent in ("validation", STEP)}

        def inside(s, e, parent):
            return any(ps <= s and e <= pe for ps, pe in spans[parent])

        per = dict.fromkeys(PHASES, 0.0)
        for p, s, e in calls:
            if e > t1 or (p == "forward" and inside(s, e, "validation")):
                continue
            per[p] += e - s
            if p in ("grad clip", "forward") and inside(s, e, STEP):
                per[STEP] -= e - s
        return t1 - t0, per


def build_bench_store(path: Path, episodes: int, length: int, resolution: int, horizon: int) -> None:
    """Synthetic episodes, their (unfitted) compact tokenizer and its latent cache, as `fvla tokenizer` writes them."""
    from fvla_rl.benchmarks.clips import build_store
    from fvla_rl.stages.tokenizer import TokenizerStageConfig, tokenizer_stage

    build_store(path, episodes, length, resolution).close()
    tokenizer_stage(
        TokenizerStageConfig(
            store=str(path),
            horizon=horizon,
            steps=0,
            eval_clips=1,
            probe=False,
            plots=False,
            progress=False,
            threads=torch.get_num_threads(),
        )
    )


def synthetic_batch(preset, batch: int, device: torch.device):
    """A cached-token batch of the preset's shapes (what the latent-cache sampler returns, minus the unused keys)."""
    from tensordict import TensorDict

    from fvla_rl import keys
    from fvla_rl.models.presets import TOKEN_DIM

    lay, head = preset.layout, preset.jvpm.head
    g = torch.Generator().manual_seed(0)
    td = TensorDict(
        {
            keys.CLIP_TOKENS: torch.randn(batch, lay.num_tokens, TOKEN_DIM, generator=g),
            keys.RECON_TARGET: torch.randn(batch, lay.num_target_tokens, TOKEN_DIM, generator=g),
            keys.ACTION_CHUNK: torch.randn(batch, head.horizon, head.action_dim, generator=g),
            keys.ACTION_MASK: torch.ones(batch, head.horizon, dtype=torch.bool),
        },
        batch_size=[batch],
    )
    if head.proprio_dim:
        td[keys.PROPRIO] = torch.randn(batch, head.proprio_dim, generator=g)
    return td.to(device)


def bare_loss(preset, device: torch.device):
    """The pretrain model and loss of ``preset`` (latent-cache input), as the stage builds them."""
    from fvla_rl.models import graphs, presets
    from fvla_rl.objectives import PretrainLoss

    model = presets.build_jvpm(preset).to(device)
    return PretrainLoss(graphs.make_pretrain_representation(model.encoder, model.decoder), model.head, recon_weight=1.0)


def load_average() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def main(argv=None) -> None:
    from fvla_rl.models import presets
    from fvla_rl.runs.train import TrainLoopConfig, setup_device

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="a smoke run: a small store, 20 stage steps, few repeats")
    p.add_argument("--model", choices=["cpu", "paper"], default="cpu", help="paper: bare step + MFU only (no stage)")
    p.add_argument(
        "--batch",
        type=int,
        default=None,
        help="clips per step (default: 8 for cpu, as `fvla bench model`; 256 for paper)",
    )
    p.add_argument(
        "--steps", type=int, default=None, help="stage steps (default 300, the stage's default; 20 with --quick)"
    )
    p.add_argument(
        "--episodes",
        type=int,
        default=None,
        help="synthetic store episodes (default 12 of 60 frames; 4 of 20 with --quick)",
    )
    p.add_argument("--logger", default="wandb", help="the stage's logger: wandb (offline, the default) | csv | none")
    p.add_argument("--device", default="auto", help="auto (CUDA when present) | cpu | cuda")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads on the CPU (0: torch default)")
    p.add_argument("--no-stage", action="store_true", help="only the bare step and MFU (synthetic batch)")
    args = p.parse_args(argv)
    device = setup_device(TrainLoopConfig(device=args.device, threads=args.threads))
    preset = presets.get_preset(args.model)
    batch = args.batch or (256 if args.model == "paper" else 8)
    steps = args.steps or (20 if args.quick else 300)
    run_stage = args.model == "cpu" and not args.no_stage
    print(
        f"preset {args.model}: batch {batch}, {preset.resolution}x{preset.resolution} x "
        f"{preset.tokenizer.clip_frames} frames, "
        f"N={preset.layout.num_tokens}, N_t={preset.layout.num_target_tokens}, device {device}"
        + (" (bf16 autocast)" if device.type == "cuda" else f", threads={torch.get_num_threads()}")
        + f"; load average {load_average()}"
    )

    width = preset.jvpm.encoder.width
    m, k, n = batch * preset.layout.num_tokens, width, int(preset.jvpm.encoder.mlp_ratio * width)
    loss_fn, sample = bare_loss(preset, device), synthetic_batch(preset, batch, device)
    opt = torch.optim.AdamW(loss_fn.parameters(), lr=1e-4, weight_decay=0.01)
    reps, mm_s = (5, 0.5) if args.quick else (30, 2.0)

    def reference() -> tuple[float, float, float]:
        """(bare step seconds, similar-size matmul FLOP/s, 2048^3 matmul FLOP/s), measured together."""
        return (
            time_call(lambda: bare_step(loss_fn, opt, sample, device), reps, warmup=2, device=device),
            matmul_flops_per_s(m, k, n, device, mm_s),
            matmul_flops_per_s(2048, 2048, 2048, device, mm_s),
        )

    # The reference is measured before and after the stage and averaged: on a shared machine the load drifts
    # over the minutes the stage runs, and both figures are printed so that the drift shows.
    before = reference()
    stage_sps = stage_logged = None
    per: dict[str, float] = {}
    if run_stage:
        from fvla_rl import keys
        from fvla_rl.stages.pretrain import PretrainConfig, pretrain

        with tempfile.TemporaryDirectory(prefix="fvla_bench_pretrain_") as tmp:
            t = time.perf_counter()
            store = Path(tmp) / "store"
            build_bench_store(
                store,
                args.episodes or (4 if args.quick else 12),
                20 if args.quick else 60,
                preset.resolution,
                horizon=17,
            )
            print(f"bench store, tokenizer and latent cache: {time.perf_counter() - t:.1f} s")
            cfg = PretrainConfig(
                store=str(store),
                run_root=tmp,
                name="bench",
                model=args.model,
                batch_size=batch,
                steps=steps,
                logger=args.logger,
                progress=False,
                threads=args.threads,
                device=args.device,
            )
            t = time.perf_counter()
            with LoopTimer() as timer:
                res = pretrain(cfg)
            end_to_end = time.perf_counter() - t
        loop_s, per = timer.loop()
        stage_sps = steps * batch / loop_s
        stage_logged = res.final["time/samples_per_s"]
        for key in (
            keys.CLIP_TOKENS,
            keys.RECON_TARGET,
            keys.ACTION_CHUNK,
        ):  # the bare step's batch is the stage's in shape
            if timer.first_batch[key].shape != sample[key].shape:
                raise RuntimeError(
                    f"the stage's batch has {key} {tuple(timer.first_batch[key].shape)}, the bare step's "
                    f"{tuple(sample[key].shape)}: the bench store's geometry no longer matches the preset"
                )
        print(
            f"stage: {steps} steps in {loop_s:.1f} s of loop "
            f"({end_to_end:.1f} s end to end, with setup and the model save)"
        )
    after = reference() if run_stage else before
    t_bare, mm, big = ((x + y) / 2 for x, y in zip(before, after))
    flops = count_flops(lambda: bare_step(loss_fn, opt, sample, device))
    achieved = flops / t_bare
    bare_sps = batch / t_bare

    print(f"\n| measurement ({args.model} preset, batch {batch}) | value |\n| --- | ---: |")
    print(f"| bare step (forward + backward + AdamW) | {t_bare * 1e3:,.1f} ms = {bare_sps:,.1f} samples/s |")
    if run_stage:
        print(f"| bare step before / after the stage | {before[0] * 1e3:,.1f} / {after[0] * 1e3:,.1f} ms |")
        print(f"| pretrain stage loop (from its first batch to its last checkpoint) | {stage_sps:,.1f} samples/s |")
        print(f"| pretrain stage, its own logged time/samples_per_s | {stage_logged:,.1f} samples/s |")
        loop_s = steps * batch / stage_sps
        for phase in PHASES:
            print(f"| stage {phase} | {per[phase]:.2f} s ({100 * per[phase] / loop_s:.1f}%) |")
        other = loop_s - sum(per.values())
        print(f"| stage other (loop bookkeeping, gates) | {other:.2f} s ({100 * other / loop_s:.1f}%) |")
        inside = 1 - (per["forward"] + per[STEP]) / loop_s
        print(f"| stage time outside forward + backward + AdamW (same steps) | {100 * inside:.1f}% |")
    print(f"| FLOPs of one step (FlopCounterMode) | {flops / 1e9:,.3f} GFLOP |")
    print(f"| achieved FLOP/s of the bare step | {achieved / 1e9:,.2f} GFLOP/s |")
    print(f"| plain matmul [{m}, {k}] @ [{k}, {n}] | {mm / 1e9:,.2f} GFLOP/s |")
    print(f"| plain matmul 2048^3 | {big / 1e9:,.2f} GFLOP/s |")
    print(f"| load average after | {load_average()} |")
    mfu = f"MFU = {100 * achieved / mm:.1f}% of a similar-size matmul ({100 * achieved / big:.1f}% of 2048^3)"
    if run_stage:
        stage_achieved = flops / (batch / stage_sps)
        print(
            f"stage overhead = {100 * (1 - stage_sps / bare_sps):.1f}% vs the bare step, "
            f"{100 * inside:.1f}% from its own "
            f"phases (target <= 10%), {mfu}; the stage's MFU = {100 * stage_achieved / mm:.1f}%"
        )
    else:
        print(mfu)


if __name__ == "__main__":
    main()
