"""The ``fvla`` command: one entry point for the stages and the store tools.

fvla pipeline [hydra overrides...]       the whole recipe at CPU scale: collect -> tokenizer -> pretrain ->
                                         align w/ and wo/ JVPM -> evaluate both (conf/pipeline.yaml)
fvla collect [hydra overrides...]        collect demos (conf/collect.yaml)
fvla tokenizer [hydra overrides...]      fit/load the tokenizer, build the latent cache (conf/tokenizer.yaml)
fvla pretrain [hydra overrides...]       joint visuomotor pretraining, runs/pretrain/<name> (conf/pretrain.yaml)
fvla align [hydra overrides...]          latent-alignment post-training of the student, runs/align/<name>
                                         (conf/align.yaml)
fvla reference [hydra overrides...]      the plain CNN reference policy on the same data, runs/reference/<name>
                                         (conf/reference.yaml)
fvla evaluate [hydra overrides...]       closed-loop ManiSkill episodes of a policy, runs/evaluate/<name>
                                         (conf/evaluate.yaml)
fvla rl [hydra overrides...]             PPO fine-tuning of a student on ManiSkill, runs/rl/<name> (conf/rl.yaml)
fvla probe STORE [--tokenizer DIR]       R² of a linear probe: tokens -> object positions (held out)
fvla analyze paac MODEL_DIR [...] --out DIR   Fig. 8: PAAC of the top-3 embedding neighbours (docs/analyses.md)
fvla analyze robustness MODEL_DIR [...] --out DIR   Tab. 14: M_f and action drift under colour jitter / pixel noise
fvla analyze views POLICY_DIR [...]   does a policy act on its views or on its proprio alone? (docs/analyses.md)
fvla store-summary STORE [--json] [--digest]   episodes / frames per task, sizes, success; a content fingerprint
fvla sweep-summary SWEEP_DIR [--json]    a sweep's trials: swept values, losses, success, run dirs (+ sweep.png)
fvla sweep-time SWEEP_DIR [...]          the sweeps' wall time at the full step counts, from a short run of them
fvla ablation-table SWEEP_DIR [...] [--table gating|lambda|recon_frame|frames] [--json]
                                         an ablation table over variants x training seeds, beside the paper's
                                         numbers (ablation.md / ablation.json; launchers/ablate_*.sh)
fvla export-video STORE EPISODE OUT.mp4  both views side by side
fvla import-lerobot ROOT STORE [...]     import a local LeRobot dataset (v2.0 / v2.1 / v3.0)
fvla check                               can ManiSkill render here?
fvla bench {collect,render,clips,demos,model,pretrain,evaluate,align,ddp,rl} [--quick]
"""

from __future__ import annotations

import argparse
import importlib
import sys


def _store_summary(argv):
    p = argparse.ArgumentParser(prog="fvla store-summary")
    p.add_argument("store")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument(
        "--digest",
        action="store_true",
        help="add the content fingerprint per column (EpisodeStore.digest: equal for the same demos, the same bytes)",
    )
    a = p.parse_args(argv)
    import json

    from fvla_rl.data.store import EpisodeStore, StoreError, format_summary

    try:
        store = EpisodeStore.open(a.store)
        s = store.summary()
        if a.digest:
            s["digest"] = store.digest()
    except StoreError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if a.json:
        print(json.dumps(s, indent=1))
    else:
        print(format_summary(s))
        if a.digest:
            print("digest: " + ", ".join(f"{k} {v}" for k, v in s["digest"].items()))
    return 0


def _sweep_summary(argv):
    p = argparse.ArgumentParser(
        prog="fvla sweep-summary", description="table + plot of a sweep's trials (finished or not)"
    )
    p.add_argument("sweep_dir", help="the sweep's hydra.sweep.dir (trial directories 0/, 1/, ...)")
    p.add_argument("--json", action="store_true", help="print the rows as JSON")
    p.add_argument("--plot", help="PNG path (default: <sweep_dir>/sweep.png)")
    a = p.parse_args(argv)
    import json
    from pathlib import Path

    from fvla_rl.runs.sweeps import format_summary, plot_summary, summarize

    try:
        rows = summarize(a.sweep_dir)
    except FileNotFoundError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(rows, indent=1) if a.json else format_summary(rows))
    png = plot_summary(rows, a.plot or Path(a.sweep_dir) / "sweep.png")
    if png and not a.json:
        print(f"plot: {png}")
    return 0


def _export_video(argv):
    p = argparse.ArgumentParser(prog="fvla export-video")
    p.add_argument("store")
    p.add_argument("episode", type=int)
    p.add_argument("out")
    p.add_argument("--scale", type=int, default=2, help="integer upscaling for viewing (default 2)")
    a = p.parse_args(argv)
    from fvla_rl.data.export import export_episode_mp4
    from fvla_rl.data.store import EpisodeStore, StoreError

    try:
        path = export_episode_mp4(EpisodeStore.open(a.store), a.episode, a.out, scale=a.scale)
    except (StoreError, IndexError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {path}")
    return 0


def _main_of(module: str):
    """``module.main(argv)``, imported only when the command runs (importing fvla_rl stays cheap)."""

    def run(argv):
        return importlib.import_module(module).main(argv)

    return run


BENCHES = {
    "collect": "fvla_rl.benchmarks.collect",
    "render": "fvla_rl.benchmarks.render",
    "clips": "fvla_rl.benchmarks.clips",
    "demos": "fvla_rl.benchmarks.demos",
    "model": "fvla_rl.benchmarks.model_step",
    "pretrain": "fvla_rl.benchmarks.pretrain",
    "evaluate": "fvla_rl.benchmarks.evaluate",
    "align": "fvla_rl.benchmarks.align",
    "ddp": "fvla_rl.benchmarks.ddp",
    "rl": "fvla_rl.benchmarks.rl",
}


def _bench(argv):
    if not argv or argv[0] not in BENCHES:
        print(f"usage: fvla bench {{{','.join(BENCHES)}}} [--quick]", file=sys.stderr)
        return 2
    return _main_of(BENCHES[argv[0]])(argv[1:])


ANALYSES = {
    "paac": "fvla_rl.analysis.paac_cli",
    "robustness": "fvla_rl.analysis.robustness_cli",
    "views": "fvla_rl.analysis.views_cli",
}  # the paper's analyses (docs/analyses.md)


def _analyze(argv):
    if not argv or argv[0] not in ANALYSES:
        print(
            f"usage: fvla analyze {{{','.join(ANALYSES)}}} ... (--help after the name for its options)", file=sys.stderr
        )
        return 2
    return _main_of(ANALYSES[argv[0]])(argv[1:])


COMMANDS = {
    "pipeline": _main_of("fvla_rl.stages.pipeline"),
    "collect": _main_of("fvla_rl.stages.collect"),
    "tokenizer": _main_of("fvla_rl.stages.tokenizer"),
    "pretrain": _main_of("fvla_rl.stages.pretrain"),
    "align": _main_of("fvla_rl.stages.align"),
    "reference": _main_of("fvla_rl.stages.reference"),
    "evaluate": _main_of("fvla_rl.stages.evaluate"),
    "rl": _main_of("fvla_rl.stages.rl"),
    "probe": _main_of("fvla_rl.stages.probe"),
    "analyze": _analyze,
    "store-summary": _store_summary,
    "sweep-summary": _sweep_summary,
    "sweep-time": _main_of("fvla_rl.analysis.sweep_time"),
    "ablation-table": _main_of("fvla_rl.analysis.ablation"),
    "export-video": _export_video,
    "import-lerobot": _main_of("fvla_rl.data.lerobot"),
    "check": lambda argv: importlib.import_module("fvla_rl.envs.check").main(),
    "bench": _bench,
}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        print(__doc__)
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    return COMMANDS[argv[0]](argv[1:]) or 0


if __name__ == "__main__":
    sys.exit(main())
