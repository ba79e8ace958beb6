"""Benchmark of one cpu-preset training step: pretraining forward+backward of a
batch of 8 clips from cached tokens and with the (compact) VAE in the loop, one student
(post-training) step, and one step of the reference CNN policy on the same current frames.
Prints the figures and the ratios VAE-in-the-loop / cached and student / reference.

    python -m fvla_rl.benchmarks.model_step --quick
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import torch
from tensordict import TensorDict

from fvla_rl import keys
from fvla_rl.benchmarks.common import bare_step, time_call


def main(argv=None) -> None:
    from fvla_rl.models import graphs, presets
    from fvla_rl.models.tokenizer import build_tokenizer
    from fvla_rl.models.teacher import Teacher
    from fvla_rl.objectives import AlignLoss, PretrainLoss

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="fewer repeats")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch intra-op threads (0: torch default); 1 is fastest on a shared 2-core machine",
    )
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    reps = 3 if args.quick else 10
    torch.manual_seed(0)
    pre = presets.get_preset("cpu")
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

    student = presets.build_student(pre)
    teacher = graphs.make_teacher_graph(Teacher(enc, target_tokens=pre.student.adapter.num_queries))
    align = AlignLoss.from_student(student, teacher, align_weight=1.0)
    sopt = torch.optim.AdamW(student.parameters(), lr=1e-4)
    sb = cached.select(keys.CLIP_TOKENS, keys.ACTION_CHUNK, keys.ACTION_MASK).clone()
    sb[keys.PIXELS] = td[keys.CLIP_PIXELS][:, 0]
    sb[keys.INSTRUCTION] = ["pick up the red cube and lift it"] * b

    def sstep():
        out = align(sb)
        sopt.zero_grad(set_to_none=True)
        (out["loss_align"] + out["loss_action"]).backward()
        sopt.step()

    t_student = time_call(sstep, reps)

    from fvla_rl.models.reference import ReferenceConfig, ReferencePolicyNet
    from fvla_rl.objectives import BCLoss

    ref = ReferencePolicyNet(ReferenceConfig(resolution=r))
    ref_loss, ropt = BCLoss(ref), torch.optim.AdamW(ref.parameters(), lr=1e-4)
    rb = sb.select(keys.PIXELS, keys.ACTION_CHUNK, keys.ACTION_MASK).clone()
    rb[keys.PROPRIO] = torch.randn(b, 18, generator=g)
    t_ref = time_call(lambda: bare_step(ref_loss, ropt, rb), reps)
    print(
        f"preset cpu: batch {b}, {pre.resolution}x{pre.resolution} x {pre.tokenizer.clip_frames} frames, "
        f"N={lay.num_tokens}, N_t={lay.num_target_tokens}, threads={torch.get_num_threads()}"
    )
    print(f"pretrain step from cached tokens   : {t_cached * 1e3:8.1f} ms")
    print(f"pretrain step with VAE in the loop : {t_vae * 1e3:8.1f} ms")
    print(f"student align step (tiny Qwen3-VL) : {t_student * 1e3:8.1f} ms")
    print(f"reference CNN step (same frames)   : {t_ref * 1e3:8.1f} ms")
    print(f"ratio vae_in_loop / cached = {t_vae / t_cached:.1f}x")
    print(f"ratio student / reference = {t_student / t_ref:.1f}x")


if __name__ == "__main__":
    main()
