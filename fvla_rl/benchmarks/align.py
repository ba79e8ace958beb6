"""Align steps/s with the frozen teacher in the loop vs with cached teacher embeddings (``teacher_cache=true``),
and the one-time cost of building that cache: cpu preset (tiny Qwen3-VL student, JVPM teacher, 64x64, 17 frames).

Both variants train the same student from the same state on the same batches (window ids drawn once); a step
reads what its variant reads from disk (``clip_tokens`` from a latent cache, or ``teacher_embedding`` from
the teacher cache), runs the AlignLoss (with the teacher graph, or without) and the optimizer step. The two
are timed in alternating rounds so that load from other jobs hits both alike, by the process's CPU time (one
torch thread: the compute a step costs, which other jobs on a shared machine barely change) and by wall time.
Weights and tokens are random (timing only); the latent cache and the teacher cache are real caches in a
temporary directory.

    python -m fvla_rl.benchmarks.align [--quick] [--windows 500] [--batch 16] [--steps 10] [--rounds 3]

Last line (CPU time): ``ratio teacher_in_loop / cached = X.XXx; build Y.Y s = break-even after Z steps``.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import torch


def main(argv=None) -> None:
    from tensordict import TensorDict

    from fvla_rl import keys
    from fvla_rl.benchmarks.common import print_table
    from fvla_rl.data.latents import LatentCache
    from fvla_rl.data.teacher_cache import build_teacher_cache
    from fvla_rl.models import graphs, presets
    from fvla_rl.models.teacher import Teacher
    from fvla_rl.objectives import AlignLoss

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="fewer windows, steps and rounds (under a minute)")
    p.add_argument(
        "--windows",
        type=int,
        default=500,
        help="windows in the latent cache (the pipeline's store holds ~330 at cache_stride 4)",
    )
    p.add_argument("--batch", type=int, default=16, help="align batch size (conf/align.yaml: 16)")
    p.add_argument("--steps", type=int, default=10, help="steps per variant per round")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--dtype", default="float16", choices=["float16", "float32"], help="teacher cache storage")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads (0: torch default)")
    args = p.parse_args(argv)
    if args.quick:
        args.windows, args.steps, args.rounds = 128, 3, 2
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    pre = presets.get_preset("cpu")
    lay, b, r = pre.layout, args.batch, pre.resolution
    teacher = Teacher(presets.build_jvpm(pre).encoder, target_tokens=pre.student.adapter.num_queries)
    g = torch.Generator().manual_seed(0)

    with tempfile.TemporaryDirectory() as tmp:
        latents = LatentCache(Path(tmp) / "latents", "bench")
        n_t = lay.num_target_tokens
        latents.write(
            (
                (
                    torch.arange(i, min(i + 64, args.windows)),
                    {
                        keys.CLIP_TOKENS: torch.randn(
                            min(64, args.windows - i), lay.num_tokens, presets.TOKEN_DIM, generator=g
                        ),
                        keys.RECON_TARGET: torch.randn(min(64, args.windows - i), n_t, presets.TOKEN_DIM, generator=g),
                    },
                )
                for i in range(0, args.windows, 64)
            ),
            info={"stride": 4},
        )
        c0, w0 = time.process_time(), time.perf_counter()
        tcache, _ = build_teacher_cache(teacher, latents, getattr(torch, args.dtype), batch_size=64)
        build_s, build_wall = time.process_time() - c0, time.perf_counter() - w0
        per_window = sum(f.stat().st_size for f in tcache.path.iterdir()) / len(tcache)

        steps = args.steps * args.rounds + 1  # + 1 warm-up step per variant
        ids = [torch.randint(args.windows, (b,), generator=g) for _ in range(steps)]
        base = [
            TensorDict(
                {
                    keys.PIXELS: torch.randint(0, 256, (b, 2, 3, r, r), dtype=torch.uint8, generator=g),
                    keys.ACTION_CHUNK: torch.randn(b, 16, 7, generator=g),
                    keys.ACTION_MASK: torch.ones(b, 16, dtype=torch.bool),
                    keys.INSTRUCTION: ["pick up the red cube and lift it"] * b,
                },
                batch_size=[b],
            )
            for _ in range(steps)
        ]

        def variant(cache, teacher_graph):
            torch.manual_seed(0)
            student = presets.build_student(pre)
            loss = AlignLoss.from_student(student, teacher_graph, align_weight=1.0)
            opt = torch.optim.AdamW(student.parameters(), lr=1e-4)
            fields = [keys.TEACHER_EMBEDDING if teacher_graph is None else keys.CLIP_TOKENS]

            def step(i):
                out = loss(base[i].clone().update(cache.get(ids[i], fields)))
                opt.zero_grad(set_to_none=True)
                (out["loss_align"] + out["loss_action"]).backward()
                opt.step()
                return float(out["align_mse"])

            return step

        loop = variant(latents, graphs.make_teacher_graph(teacher))
        cached = variant(tcache, None)
        mse = abs(loop(0) - cached(0))  # warm-up; the same first batch and student give the same align MSE
        times = {loop: ([], []), cached: ([], [])}  # (cpu, wall) per round
        for k in range(args.rounds):
            for step in (loop, cached) if k % 2 == 0 else (cached, loop):
                c0, w0 = time.process_time(), time.perf_counter()
                for i in range(1 + k * args.steps, 1 + (k + 1) * args.steps):
                    step(i)
                times[step][0].append((time.process_time() - c0) / args.steps)
                times[step][1].append((time.perf_counter() - w0) / args.steps)
        c0 = time.process_time()
        for i in ids:
            teacher(latents.get(i, [keys.CLIP_TOKENS])[keys.CLIP_TOKENS])
        t_teacher = (time.process_time() - c0) / len(ids)

    (a, a_wall), (c, c_wall) = ([statistics.median(t) for t in times[v]] for v in (loop, cached))
    saved = a - c
    print(
        f"preset cpu: batch {b}, {r}x{r} x {pre.tokenizer.clip_frames} frames, N={lay.num_tokens} tokens, M_f "
        f"[{pre.student.adapter.num_queries}, {pre.jvpm.encoder.width}] {args.dtype}, {args.windows} windows, "
        f"threads={torch.get_num_threads()}, "
        f"{args.rounds} rounds x {args.steps} steps, |align_mse loop - cached| at step 1 = {mse:.2e}"
    )
    print_table(
        "align step, teacher in the loop vs cached M_f (CPU time; wall time on a loaded machine in brackets)",
        [
            (
                "step with the teacher in the loop",
                a * 1e3,
                f"ms CPU ({a_wall * 1e3:,.0f} ms wall, {1 / a_wall:.2f} steps/s)",
            ),
            (
                "step with cached teacher embeddings",
                c * 1e3,
                f"ms CPU ({c_wall * 1e3:,.0f} ms wall, {1 / c_wall:.2f} steps/s)",
            ),
            ("teacher forward + latent read, one batch", t_teacher * 1e3, "ms CPU"),
            ("teacher cache build, all windows", build_s, f"s CPU ({build_wall:.1f} s wall)"),
            ("teacher cache size per window", per_window / 1024, "KiB"),
        ],
    )
    even = (
        f"break-even after {build_s / saved:,.0f} steps"
        if saved > 0
        else "no break-even (the cached step is not faster)"
    )
    print(f"ratio teacher_in_loop / cached = {a / c:.2f}x; build {build_s:.1f} s = {even}")


if __name__ == "__main__":
    main()
