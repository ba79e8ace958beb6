"""Stage `pipeline`: the whole FutureVLA recipe at CPU scale, every artifact in one directory (the README's
main job).

    collect demos (Ray workers) -> fit the compact tokenizer + latent cache -> pretrain (JVPM)
      -> align with JVPM (beta > 0) and without (beta = 0, the paper's baseline)
      -> the reference policy (small CNN per view + proprio) on the same store, windows and normaliser
      -> evaluate the demonstrator (the motion planner: the ceiling), the reference and both students on the same
         held-out seeds and episode limit -> one table of success rates with 95% intervals

Run (defaults in ``conf/pipeline.yaml``)::

    fvla pipeline                                   # or: python -m fvla_rl.stages.pipeline
    fvla pipeline root=runs/big episodes_per_task=100 pretrain_steps=3000 align_steps=2000 eval_episodes=50
    fvla pipeline store=runs/pipeline/store ablation=c seed=1 baseline=false references=false   # one Tab. 5 trial

The variant knobs of the paper's ablations (launchers/ablate_*.sh, docs/analyses.md "Ablations") are passed on to
the stages that read them, and only where they differ from their defaults (so a default pipeline's ``stages.json``
stays what it was): ``ablation`` (Tab. 5's letter, pretrain's config group; ``a`` trains no teacher, only the wo/
JVPM student), ``recon_weight`` (Tab. 11's lambda, pretrain), ``recon_frame`` (Tab. 13, tokenizer and pretrain; align
reads it from the teacher), ``horizon`` / ``frames`` (Fig. 4/5 and Tab. 16's frame strategy: tokenizer, pretrain and
both students, whose latent cache and token count depend on it). With ``store=`` that store must already hold the
latent cache of the variant's strategy (the launchers build it; the stages refuse with the command otherwise).

Layout of ``root``: ``store/`` (episodes, ``tokenizer/``, ``latents/``), ``pretrain/default``,
``align/jvpm``, ``align/wo_jvpm``, ``reference/cnn``, ``evaluate/{demonstrator,reference,jvpm,wo_jvpm}`` (run
directories of the stages, :mod:`fvla_rl.runs`), ``stages.json`` (which stages finished, with the settings they ran
with) and ``summary.json``. Each stage is composed from its own ``conf/<stage>.yaml`` plus the overrides below, so it
runs exactly as ``fvla <stage> ...`` would; a rerun skips the stages that finished with the same settings and resumes
the one that was interrupted (collect, tokenizer and the training stages all resume). Low success at this scale is
expected and reported as measured.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path

from fvla_rl.collectors.evaluation import TEST_SEED
from fvla_rl.machine import machine_info
from fvla_rl.models.presets import ModelSizes, model_sizes, size_overrides


@dataclass
class PipelineConfig:
    root: str = "runs/pipeline"
    store: str | None = None  # an existing store with its tokenizer + latent cache: collect and tokenizer are skipped
    experiment: str = "default"  # wandb group of the training runs (a sweep's name)
    tasks: list[str] = field(default_factory=lambda: ["PickCube", "PushCube"])
    episodes_per_task: int = 25
    workers: int = 2
    resolution: int = 64
    # the compact VAE's fit (None: conf/tokenizer.yaml's 300): minutes go to demos and training
    tokenizer_steps: int | None = 150
    # the tokenizer's linear probe (tokens -> object positions): a diagnostic, ~1 min here
    tokenizer_probe: bool = False
    pretrain_steps: int = 300
    align_steps: int = 1000  # at the students' patch 4 (conf/pipeline/model/cpu.yaml; docs/results.md)
    # both students' batch (align's batch_size, 16): 32 with 150 demos per task gave the student PickCube 7/20
    # validation scenes against 1-2/20 at 16 (docs/results.md "More demos"); the reference keeps its 32
    align_batch_size: int = 16
    align_weight: float = 1.0  # beta of the w/ JVPM student (decays to 0); the baseline uses 0
    recon_weight: float = 1.0  # the paper's lambda (pretrain's recon_weight; Tab. 11)
    # Tab. 5 variant, pretrain's config group: a (no pretraining: the wo/ JVPM student only) | b | c | d
    ablation: str = "d"
    recon_frame: str = "first"  # Tab. 13: the frame pretrain's visual stream reconstructs (first | last)
    encoding: str = "clip"  # Tab. 12: clip (the 3D VAE over the window) | per_frame (each frame on its own)
    horizon: int = 17  # clip window in frames (4N+1; Fig. 5): tokenizer cache, pretrain, both students
    frames: int | None = None  # frame-index strategy 2 | 5 | 9 | 17 (Tab. 16, Fig. 4); None: every frame of the window
    baseline: bool = True  # also train and evaluate the wo/ JVPM student (beta = 0)
    # the table's reference rows: the demonstrator on the same seeds and the CNN reference policy
    references: bool = True
    # the reference's steps at batch 32: a patch-4 student's 1000 steps at batch 16 in wall time (measured)
    reference_steps: int = 2500
    window_stride: int = 4  # the latent cache's stride (tokenizer cache_stride) and the windows of every policy
    concurrent: int = 2  # steps side by side as processes (tokenizer fit, pretrain, students, reference); 1: in turn
    # oft: the cpu preset's OFT student reads its image tokens through a readout and acts on them (docs/results.md
    # "Levers": 9/20 PushCube validation scenes against 2/20 for the flow student, which ignores its views)
    head: str = "oft"
    # the students' proprio_dropout (align): with the image readout 13/20 PushCube validation scenes against 9/20
    # without (docs/results.md "Levers"); the reference keeps its proprio on every sample, as measured
    proprio_dropout: float = 0.3
    # every stage's scale: model=cpu|paper (config group `model`; conf/pipeline/model/cpu.yaml gives the students patch
    # 4); pretrain and align also get the sizes set here (model.width=..., fvla_rl.models.presets.ModelSizes), the
    # backbone's (model.backbone.patch_size=...) only align
    model: ModelSizes = field(default_factory=ModelSizes)
    vae_path: str | None = None  # model=paper: the Wan2.2 VAE directory
    vlm_path: str | None = None  # model=paper: the Qwen3-VL-4B-Instruct directory
    eval_episodes: int = 10
    eval_max_steps: int | None = None  # the episode limit; None: the imitation limit (100 for PushCube / PickCube)
    # the first scene seed of every row's evaluation: evaluate's test scenes (100000..); a lever is chosen on the
    # validation scenes, eval_seed=200000
    eval_seed: int = TEST_SEED
    execute_steps: int = 8
    # the students' and the reference's moving average of the weights (training's ema_decay; 0: off), their saved model
    ema_decay: float = 0.0
    seed: int = 0
    logger: str = "wandb"
    progress: bool = True

    def __post_init__(self):
        from fvla_rl.data.clips import frame_offsets

        self.model = model_sizes(self.model)  # a preset name or the composed node: checked and filled in
        if self.model.name == "paper" and not (self.vae_path and self.vlm_path):
            raise ValueError(
                "model=paper runs every stage at the paper preset: give vae_path=<Wan2.2 VAE dir> and "
                "vlm_path=<Qwen3-VL-4B-Instruct dir> (neither can be downloaded here)."
            )
        from fvla_rl.models.gating import LETTERS

        # `ablation=c` on the command line is pretrain's group choice (conf/ablation/c.yaml), which writes the variant's
        # name; the pipeline keeps the letter it passes on (and records), so both are accepted
        self.ablation = LETTERS.get(self.ablation, self.ablation)
        if self.ablation not in LETTERS.values():
            raise ValueError(
                f"ablation is a Table 5 variant letter, as pretrain's config group: one of {sorted(LETTERS.values())} "
                "(a: no pretraining, b: motor tokens only, c: split without the gate, d: full JVPM), "
                f"got {self.ablation!r}"
            )
        if self.ablation == "a" and not self.baseline:
            raise ValueError(
                "ablation=a (no future guidance) trains only the wo/ JVPM student, which baseline=false leaves out: "
                "drop baseline=false (variant a is the baseline)"
            )
        if self.recon_frame not in ("first", "last"):
            raise ValueError(f"recon_frame must be 'first' or 'last' (Table 13), got {self.recon_frame!r}")
        from fvla_rl.models.tokenizer import check_encoding

        check_encoding(self.encoding)
        frame_offsets(
            self.horizon, self.frames
        )  # a horizon that is not 4N+1, or a strategy it cannot hold: the clear error now


def differs(cfg: PipelineConfig, name: str) -> bool:
    """The field ``name`` is not at :class:`PipelineConfig`'s default (which every stage's own default equals)."""
    from dataclasses import fields

    default = next(f.default for f in fields(PipelineConfig) if f.name == name)
    return getattr(cfg, name) != default


def student_row(cfg: PipelineConfig) -> str:
    """The row of the student this pipeline's variant trains: the w/ JVPM one, or the wo/ JVPM one for ablation a."""
    return "wo_jvpm" if cfg.ablation == "a" else "jvpm"


def stage_overrides(cfg: PipelineConfig) -> dict[str, list[str]]:
    """Each stage's Hydra overrides: what the pipeline runs, written as the equivalent CLI command. The variant knobs
    (``ablation``, ``recon_frame``, ``horizon``, ``frames``) appear only where they differ from the default, so a
    default pipeline's commands (and its ``stages.json``) are the ones it always ran."""
    root = Path(cfg.root)
    store = Path(cfg.store) if cfg.store else root / "store"
    common = [
        f"run_root={root}",
        f"logger={cfg.logger}",
        f"progress={str(cfg.progress).lower()}",
        f"seed={cfg.seed}",
        f"experiment={cfg.experiment}",
    ]
    tasks = "[" + ",".join(cfg.tasks) + "]"
    teacher = root / "pretrain" / "default" / "model"
    # the CPU scale is every stage's default; model=paper is passed on with the weights it needs
    paper = cfg.model.name == "paper"
    model = ["model=paper"] if paper else []
    sizes = size_overrides(cfg.model)  # the students' sizes where they differ from the preset's
    # pretrain's: the backbone's belong to the student alone (pretrain builds no VLM)
    pretrain_sizes = [o for o in sizes if not o.startswith("model.backbone.")]
    windows = [f"window_stride={cfg.window_stride}"]
    ema = [f"ema_decay={cfg.ema_decay}"] if differs(cfg, "ema_decay") else []  # the policies', not the teacher's
    # the clip strategy decides the latent cache (its fingerprint) and the token count of M_f and F_a: every stage
    # that builds or reads clips gets it; recon_frame changes the cache's target (tokenizer) and what pretrain
    # reconstructs (align reads it from the teacher's model directory)
    clip = ([f"horizon={cfg.horizon}"] if differs(cfg, "horizon") else []) + (
        [f"frames={cfg.frames}"] if differs(cfg, "frames") else []
    )
    # recon_frame and Table 12's encoding (the cache's tokens, the teacher's layout): align reads both from the teacher
    target = [f"recon_frame={cfg.recon_frame}"] if differs(cfg, "recon_frame") else []
    target += [f"encoding={cfg.encoding}"] if differs(cfg, "encoding") else []
    variant = (
        [f"ablation={cfg.ablation}"] if differs(cfg, "ablation") else []
    )  # the group choice, as `fvla pretrain ablation=c`
    align = (
        [
            f"store={store}",
            f"teacher={teacher}",
            f"steps={cfg.align_steps}",
            f"head={cfg.head}",
            f"proprio_dropout={cfg.proprio_dropout}",
        ]
        + common
        + model
        + sizes
        + windows
        + ([f"pretrained_path={cfg.vlm_path}"] if paper else [])
        + clip
        + ([f"batch_size={cfg.align_batch_size}"] if differs(cfg, "align_batch_size") else [])
        + ema
    )
    scenes = [f"max_steps={cfg.eval_max_steps}"] if cfg.eval_max_steps else []  # the limit and the first seed
    scenes += [f"seed={cfg.eval_seed}"] if differs(cfg, "eval_seed") else []
    evaluate = [
        f"store={store}",
        f"tasks={tasks}",
        f"episodes_per_task={cfg.eval_episodes}",
        f"execute_steps={cfg.execute_steps}",
        f"workers={cfg.workers}",
        f"run_root={root}",
        f"progress={str(cfg.progress).lower()}",
    ] + scenes
    steps = {
        "collect": [
            f"store={store}",
            f"tasks={tasks}",
            f"episodes_per_task={cfg.episodes_per_task}",
            f"workers={cfg.workers}",
            f"resolution={cfg.resolution}",
            f"seed={cfg.seed}",
            f"progress={str(cfg.progress).lower()}",
        ]
        + model,
        "tokenizer": [
            f"store={store}",
            f"seed={cfg.seed}",
            f"progress={str(cfg.progress).lower()}",
            f"cache_stride={cfg.window_stride}",
        ]
        + ([f"steps={cfg.tokenizer_steps}"] if cfg.tokenizer_steps else [])
        + ([] if cfg.tokenizer_probe else ["probe=false"])
        + (model + [f"pretrained_path={cfg.vae_path}"] if paper else [])
        + clip
        + target,
        "pretrain": [
            f"store={store}",
            f"steps={cfg.pretrain_steps}",
            f"head={cfg.head}",
            f"recon_weight={cfg.recon_weight}",
        ]
        + common
        + (model + [f"tokenizer_dir={cfg.vae_path}"] if paper else [])
        + pretrain_sizes
        + variant
        + target
        + clip,
        "align_jvpm": align + ["name=jvpm", f"align_weight={cfg.align_weight}"],
        "align_wo_jvpm": align + ["name=wo_jvpm", "align_weight=0"],
        "reference": [f"store={store}", f"steps={cfg.reference_steps}", "name=cnn"] + common + windows + ema,
        "evaluate_demonstrator": evaluate + ["name=demonstrator", "policy=demonstrator"],
        "evaluate_reference": evaluate + ["name=reference", f"policy={root / 'reference' / 'cnn' / 'model'}"],
        "evaluate_jvpm": evaluate + ["name=jvpm", f"policy={root / 'align' / 'jvpm' / 'model'}"],
        "evaluate_wo_jvpm": evaluate + ["name=wo_jvpm", f"policy={root / 'align' / 'wo_jvpm' / 'model'}"],
    }
    skip = (
        ({"collect", "tokenizer"} if cfg.store else set())
        | (set() if cfg.baseline else {"align_wo_jvpm", "evaluate_wo_jvpm"})
        | (set() if cfg.references else {"reference", "evaluate_demonstrator", "evaluate_reference"})
        | ({"pretrain", "align_jvpm", "evaluate_jvpm"} if cfg.ablation == "a" else set())
    )  # (a): no teacher to train
    return {k: v for k, v in steps.items() if k not in skip}


def pipeline(cfg: PipelineConfig) -> dict:
    from fvla_rl.atomic import atomic_write_json
    from fvla_rl.stages.align import align
    from fvla_rl.stages.collect import collect
    from fvla_rl.stages.evaluate import evaluate
    from fvla_rl.collectors.evaluation import format_table
    from fvla_rl.stages.pretrain import pretrain
    from fvla_rl.stages.reference import reference
    from fvla_rl.stages.tokenizer import tokenizer_stage

    root = Path(cfg.root)
    root.mkdir(parents=True, exist_ok=True)
    marker = root / "stages.json"
    done = json.loads(marker.read_text()) if marker.exists() else {}
    evaluators: dict = {}  # every row is evaluated by one pool of workers (same seeds, limit and rendering)
    run_fn = {
        "collect": collect,
        "tokenizer": tokenizer_stage,
        "pretrain": pretrain,
        "align": align,
        "reference": reference,
        "evaluate": partial(evaluate, evaluators=evaluators),
    }
    try:
        results = run_steps(cfg, stage_overrides(cfg), run_fn, done, marker)
    finally:
        for evaluator in evaluators.values():
            evaluator.close()
    summary = make_summary(cfg, done, results)
    atomic_write_json(root / "summary.json", summary)
    print("\n[pipeline] closed-loop success on the same held-out seeds, episode limit and execute_steps")
    print(format_table({ROW_NAMES.get(name, name): r for name, r in results.items()}))
    print(
        f"\nartifacts under {root}: store/ (episodes, tokenizer/, latents/, teacher_cache/), pretrain/default, "
        "align/{jvpm,wo_jvpm}, "
        f"reference/cnn, evaluate/{{demonstrator,reference,jvpm,wo_jvpm}} (results.json, videos/), summary.json"
    )
    return summary


def run_steps(
    cfg: PipelineConfig, steps: dict[str, list[str]], run_fn: dict, done: dict, marker: Path
) -> dict[str, dict]:
    """Run the ``steps`` not ``done`` with the same settings, each recorded in ``done`` and ``marker`` as it finishes;
    returns the evaluations' results by row (those done earlier read back from their results.json)."""
    from fvla_rl.atomic import atomic_write_json
    from fvla_rl.config import compose_stage

    root = Path(cfg.root)
    results, timings, ran = {}, {}, set()
    for step, overrides in steps.items():
        stage = step.split("_")[0]
        if step in ran:
            continue
        if done.get(step, {}).get("overrides") == overrides:
            print(f"[pipeline] {step}: done earlier with the same settings, reused")
            if stage == "evaluate":
                results[step.removeprefix("evaluate_")] = json.loads(
                    (root / "evaluate" / step.removeprefix("evaluate_") / "results.json").read_text()
                )
            continue
        if step in TRAINING and cfg.concurrent > 1:  # every training step left, side by side (one process each)
            todo = {s: o for s, o in steps.items() if s in TRAINING and done.get(s, {}).get("overrides") != o}
            for name, seconds in train_concurrently(todo, cfg.concurrent, root):
                done[name] = {"overrides": todo[name], "seconds": seconds}
                atomic_write_json(marker, done)
                ran.add(name)
            continue
        print(f"\n[pipeline] {step}: fvla {stage} {' '.join(overrides)}", flush=True)
        t0 = time.perf_counter()
        out = run_fn[stage](compose_stage(stage, overrides))
        timings[step] = round(time.perf_counter() - t0, 1)
        if stage == "collect":
            from fvla_rl.data.store import format_summary

            print(format_summary(out.summary()))
        print(f"[pipeline] {step}: {timings[step]:.0f} s", flush=True)
        if stage == "evaluate":
            results[step.removeprefix("evaluate_")] = out
        done[step] = {"overrides": overrides, "seconds": timings[step]}
        atomic_write_json(marker, done)
    return results


def make_summary(cfg: PipelineConfig, done: dict, results: dict[str, dict]) -> dict:
    """``summary.json``: the config, seconds per step, per row (``{name: evaluate results}``) the success per task and
    overall, its 95% interval and the counts ``[successes, episodes]`` (``fvla ablation-table`` pools them over training
    seeds), the episode limit, the machine (:mod:`fvla_rl.machine`), and ``student``: the row of the variant's
    student, whose overall success is ``objective`` (what a sweep over the pipeline maximises)."""
    student = student_row(cfg)
    summary = {
        "config": asdict(cfg),
        "seconds": {k: v["seconds"] for k, v in done.items()},
        "success": {
            name: {t: r["tasks"][t]["success_rate"] for t in r["tasks"]} | {"overall": r["overall"]["success_rate"]}
            for name, r in results.items()
        },
        "ci95": {name: r["overall"]["ci95"] for name, r in results.items()},
        "counts": {
            name: {t: [r["tasks"][t]["successes"], r["tasks"][t]["episodes"]] for t in r["tasks"]}
            | {"overall": [r["overall"]["successes"], r["overall"]["episodes"]]}
            for name, r in results.items()
        },
        "student": student,
    }
    summary["objective"] = summary["success"][student]["overall"] if student in results else None
    summary["root"] = str(Path(cfg.root))
    summary["max_steps"] = next(iter(results.values()))["max_steps"] if results else None  # the limit of every row
    summary["machine"] = machine_info()  # where the stages ran: another CPU type can train another student
    return summary


# the steps that train (one core each): with concurrent > 1 they run side by side as processes, each when the step it
# needs has finished. The tokenizer fit is one of them: the reference and the wo/ JVPM student read only the frames,
# so they train beside it instead of leaving a core idle for its minutes (docs/stages/pipeline.md).
TRAINING = ("tokenizer", "pretrain", "align_jvpm", "align_wo_jvpm", "reference")
NEEDS = {"pretrain": "tokenizer", "align_jvpm": "pretrain"}  # pretrain reads the latent cache; the student its teacher


def ready(waiting, running) -> list[str]:
    """The steps of ``waiting`` (in order) whose prerequisite in :data:`NEEDS` is neither waiting nor running."""
    return [s for s in waiting if NEEDS.get(s) not in waiting and NEEDS.get(s) not in running]


def train_concurrently(steps: dict[str, list[str]], slots: int, root: Path):
    """Run the training ``steps`` as ``fvla <stage>`` processes, at most ``slots`` at a time and each after the step it
    needs (:data:`NEEDS`); yields ``(step, seconds)`` as each one finishes. Each process logs to
    ``<root>/logs/<step>.log``; a failed one stops the others and raises with its log's tail. On a 2-core machine two
    single-threaded trainings side by side take about the time of one (docs/stages/pipeline.md)."""
    import subprocess
    import sys

    logs = root / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    waiting, running, finished = dict(steps), {}, set()
    try:
        while waiting or running:
            for step in ready(waiting, running):
                if len(running) >= slots:
                    break
                stage = step.split("_")[0]
                overrides = waiting.pop(step)
                cmd = [
                    sys.executable,
                    "-m",
                    f"fvla_rl.stages.{stage}",
                    *overrides,
                    "progress=false",
                    f"hydra.run.dir={logs / step}",
                    "hydra.output_subdir=null",
                ]
                print(
                    (
                        f"\n[pipeline] {step} (in the background, log {logs / f'{step}.log'}): "
                        f"fvla {stage} {' '.join(overrides)}"
                    ),
                    flush=True,
                )
                log = open(logs / f"{step}.log", "w")
                running[step] = (subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT), time.perf_counter(), log)
            time.sleep(1.0)
            for step, (proc, t0, log) in list(running.items()):
                if proc.poll() is None:
                    continue
                log.close()
                del running[step]
                if proc.returncode != 0:
                    tail = (logs / f"{step}.log").read_text().strip().splitlines()[-15:]
                    raise RuntimeError(
                        f"pipeline step {step} failed (exit {proc.returncode}); the end of {logs / f'{step}.log'}:\n"
                        + "\n".join(tail)
                    )
                finished.add(step)
                seconds = round(time.perf_counter() - t0, 1)
                print(f"[pipeline] {step}: {seconds:.0f} s", flush=True)
                yield step, seconds
    finally:
        for proc, _, log in running.values():
            proc.terminate()
            proc.wait()
            log.close()


ROW_NAMES = {
    "demonstrator": "demonstrator (ceiling)",
    "reference": "reference CNN",
    "jvpm": "w/ JVPM",
    "wo_jvpm": "wo/ JVPM (beta=0)",
}

SCHEMA = PipelineConfig  # what conf/pipeline.yaml is checked against (tests/test_config.py)


def main(argv: list[str] | None = None) -> None:
    from fvla_rl.config import run_stage

    run_stage("pipeline", pipeline, argv)


if __name__ == "__main__":
    main()
