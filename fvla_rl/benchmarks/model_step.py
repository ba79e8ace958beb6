"""Benchmark of one cpu-preset training step: pretraining forward+backward of a
batch of 8 clips from cached tokens and with the (compact) VAE in the loop, one student
(post-training) step, and one step of the reference CNN policy on the same current frames.
Prints the figures and the ratios VAE-in-the-loop / cached and student / reference. Sizes given as overrides
(``model.backbone.patch_size=4``, the align stage's ``model`` node, docs/models.md) time the sized models, with the
preset's student step timed in the same run as their baseline (ratio sized / preset).

    python -m fvla_rl.benchmarks.model_step --quick
    python -m fvla_rl.benchmarks.model_step --quick --batch 16 --head oft model.backbone.patch_size=4
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import torch
from tensordict import TensorDict

from fvla_rl import keys
from fvla_rl.benchmarks.common import bare_step, time_call
from fvla_rl.config import compose_stage


def main(argv=None) -> None:
    from fvla_rl.models import graphs, presets
    from fvla_rl.models.tokenizer import build_tokenizer
    from fvla_rl.objectives import PretrainLoss

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="fewer repeats")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch intra-op threads (0: torch default); 1 is fastest on a shared 2-core machine",
    )
    p.add_argument(
        "--head", choices=["flow", "oft"], default="flow", help="the action heads (pretrain's and the student's)"
    )
    p.add_argument("sizes", nargs="*", help="model.<key>=<value> overrides of the cpu preset (docs/models.md)")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    reps = 3 if args.quick else 10
    torch.manual_seed(0)
    if args.sizes and not all(o.startswith("model.") for o in args.sizes):
        p.error(f"sizes are model.<key>=<value> overrides (e.g. model.backbone.patch_size=4), got {args.sizes}")
    sizes = compose_stage("align", args.sizes).model if args.sizes else "cpu"
    pre = presets.get_preset(sizes, head=args.head)
    lay, b, r = pre.layout, args.batch, pre.resolution
    model = presets.build_jvpm(pre)
    enc, dec, head = model.encoder, model.decoder, model.head
    # An unfitted compact VAE costs the same as a fitted one: timing only.
    tok = build_tokenizer(replace(pre.tokenizer, allow_random=True))
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    g = torch.Generator().manual_seed(0)
    td = TensorDict(
        {
            keys.CLIP_PIXELS: torch.randint(
                0, 256, (b, pre.tokenizer.clip_frames, 2, 3, r, r), dtype=torch.uint8, generator=g
            ),
            keys.ACTION_CHUNK: torch.randn(b, 16, 7, generator=g),
            keys.ACTION_MASK: torch.ones(b, 16, dtype=torch.bool),
        },
        batch_size=[b],
    )
    cached = td.update(dict(zip((keys.CLIP_TOKENS, keys.RECON_TARGET), tok(td[keys.CLIP_PIXELS]))))
    loss_cached = PretrainLoss(graphs.make_pretrain_representation(enc, dec), head, recon_weight=1.0)
    loss_vae = PretrainLoss(graphs.make_pretrain_representation(enc, dec, tokenizer=tok), head, recon_weight=1.0)

    t_cached = time_call(lambda: bare_step(loss_cached, opt, cached), reps)
    t_vae = time_call(
        lambda: bare_step(loss_vae, opt, td.exclude(keys.CLIP_TOKENS, keys.RECON_TARGET)), max(1, reps // 3)
    )

    sb = cached.select(keys.CLIP_TOKENS, keys.ACTION_CHUNK, keys.ACTION_MASK).clone()
    sb[keys.PIXELS] = td[keys.CLIP_PIXELS][:, 0]
    sb[keys.INSTRUCTION] = ["pick up the red cube and lift it"] * b
    t_student = time_call(student_step(pre, enc, sb), reps)
    # the preset's student (and a teacher of its width) on the same batch: the baseline of sized models
    if args.sizes:
        preset = presets.get_preset("cpu", head=args.head)
        t_preset = time_call(student_step(preset, presets.build_jvpm(preset).encoder, sb), reps)

    from fvla_rl.models.reference import ReferenceConfig, ReferencePolicyNet
    from fvla_rl.objectives import BCLoss

    ref = ReferencePolicyNet(ReferenceConfig(resolution=r))
    ref_loss, ropt = BCLoss(ref), torch.optim.AdamW(ref.parameters(), lr=1e-4)
    rb = sb.select(keys.PIXELS, keys.ACTION_CHUNK, keys.ACTION_MASK).clone()
    rb[keys.PROPRIO] = torch.randn(b, ref.config.proprio_dim, generator=g)
    t_ref = time_call(lambda: bare_step(ref_loss, ropt, rb), reps)
    print(
        f"preset cpu{' with ' + ' '.join(args.sizes) if args.sizes else ''}: batch {b}, head {args.head}, "
        f"{pre.resolution}x{pre.resolution} x {pre.tokenizer.clip_frames} frames, "
        f"N={lay.num_tokens}, N_t={lay.num_target_tokens}, threads={torch.get_num_threads()}"
    )
    print(f"pretrain step from cached tokens   : {t_cached * 1e3:8.1f} ms")
    print(f"pretrain step with VAE in the loop : {t_vae * 1e3:8.1f} ms")
    print(f"student align step (tiny Qwen3-VL) : {t_student * 1e3:8.1f} ms")
    print(f"reference CNN step (same frames)   : {t_ref * 1e3:8.1f} ms")
    print(f"ratio vae_in_loop / cached = {t_vae / t_cached:.1f}x")
    print(f"ratio student / reference = {t_student / t_ref:.1f}x")
    if args.sizes:
        print(f"student step at the preset's sizes : {t_preset * 1e3:8.1f} ms")
        print(f"ratio sized / preset student = {t_student / t_preset:.2f}x")


def student_step(pre, encoder, batch):
    """One align step (forward, backward, AdamW) of the student of ``pre`` against a teacher on ``encoder``, as a
    function to time."""
    from fvla_rl.models import graphs, presets
    from fvla_rl.models.teacher import Teacher
    from fvla_rl.objectives import AlignLoss

    student = presets.build_student(pre)
    teacher = graphs.make_teacher_graph(Teacher(encoder, target_tokens=pre.student.adapter.num_queries))
    loss = AlignLoss.from_student(student, teacher, align_weight=1.0)
    opt = torch.optim.AdamW(student.parameters(), lr=1e-4)

    def step():
        out = loss(batch)
        opt.zero_grad(set_to_none=True)
        (out["loss_align"] + out["loss_action"]).backward()
        opt.step()

    return step


if __name__ == "__main__":
    main()
