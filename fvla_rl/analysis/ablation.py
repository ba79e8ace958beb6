"""``fvla ablation-table SWEEP_DIR [SWEEP_DIR ...]``: one of the paper's ablation tables from pipeline sweeps over
variants x training seeds, beside the paper's numbers for it.

    launchers/ablate_gating.sh STORE         sweeps/gating_base/  ablation=a (the wo/ JVPM student) + the reference rows
                                             sweeps/gating/       ablation=b,c,d            (each x seed=0,1,2)
    fvla ablation-table sweeps/gating_base sweeps/gating --table gating --out sweeps/gating
        -> sweeps/gating/ablation.md, sweeps/gating/ablation.json

Tables (:data:`TABLES`): ``gating`` (Tab. 5, variants a-d), ``lambda`` (Tab. 11, recon_weight 0.5 / 1 / 1.5),
``recon_frame`` (Tab. 13, first / last frame), ``frames`` (Fig. 4: 2 / 5 / 9 / 17 frames of a 17-frame window, Tab. 16's
indices; Fig. 5: horizons 9 / 13 / 17 / 21), ``encoding`` (Tab. 12: every frame encoded on its own vs the 3D VAE over
the clip; the paper's single-frame encoder is a VQ-GAN, ours the same VAE's image mode, fvla_rl.models.tokenizer).

What it reads: every trial (job directory) of each sweep (``fvla_rl.runs.sweeps``), and of a finished trial its
pipeline's ``summary.json``: the config (which variant, which training seed) and per row (``jvpm``, ``wo_jvpm``,
``reference``, ``demonstrator``) the success counts per task and the episode limit. A row is a sample of a variant
(:class:`Variant`: the knobs that reach the student it evaluates) at a training seed; the wo/ JVPM student's
variant is (a) whatever the trial pretrained, since no teacher reaches it. Per variant, over its seeds: success per
task and overall pooled over every episode with a 95% Wilson interval, each seed's overall success, their spread
(min-max and standard deviation), the episode limit, and the paper's row. The demonstrator is not trained, so it is
one evaluation, not pooled over seeds. Trials that failed or have not finished, and seeds a variant lacks, are
listed with the reason; settings that differ between trials (which would make the rows incomparable) are warned of.

The paper's numbers are SimplerEnv WidowX success rates at the paper's scale (GR00T-style head), not ManiSkill:
compare the order of the variants and whether our intervals separate them, not the values.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

from fvla_rl.collectors.evaluation import difference, wilson_interval

# PipelineConfig fields a variant is made of
KNOBS = ("ablation", "recon_weight", "recon_frame", "horizon", "frames", "encoding")
# they reach the tokenizer's cache and pretrain only: the wo/ JVPM student never sees them
PRETRAIN_ONLY = ("recon_weight", "recon_frame", "encoding")
REFERENCE, DEMONSTRATOR = "reference", "demonstrator"  # the pipeline's reference rows
ROW_NAMES = {REFERENCE: "reference CNN", DEMONSTRATOR: "demonstrator (ceiling)"}
# settings that must be equal for trials to be compared: a warning names any that differ
COMPARED = (
    "tasks",
    "episodes_per_task",
    "resolution",
    "eval_episodes",
    "eval_max_steps",
    "execute_steps",
    "pretrain_steps",
    "align_steps",
    "align_batch_size",
    "align_weight",
    "reference_steps",
    "window_stride",
    "head",
    "model",
    "store",
)
# settings that only some trials use, compared among those (what expected_keys says a trial evaluates): the
# reference's steps where it trains the reference, the teacher's where it has a pretrained variant's row
USED_WHEN = {
    "reference_steps": lambda c: REFERENCE in expected_keys(c),
    "pretrain_steps": lambda c: any(isinstance(k, Variant) and k.ablation != "a" for k in expected_keys(c)),
}


class Variant(NamedTuple):
    """The knobs of one ablation variant, normalised (``frames`` None for every frame of the window)."""

    ablation: str
    recon_weight: float
    recon_frame: str
    horizon: int
    frames: int | None
    encoding: str = "clip"


def pipeline_defaults() -> dict:
    from dataclasses import MISSING, fields

    from fvla_rl.stages.pipeline import PipelineConfig

    return {f.name: f.default if f.default is not MISSING else f.default_factory() for f in fields(PipelineConfig)}


def variant_of(config: dict, student: str = "jvpm") -> Variant:
    """The variant of the ``student`` row (``jvpm`` or ``wo_jvpm``) of a pipeline trial with this ``config``."""
    d = pipeline_defaults()
    c = {k: config.get(k, d[k]) for k in KNOBS}  # a summary from before the pipeline had the knob: its default
    if student == "wo_jvpm":  # no teacher reaches it: whatever the trial pretrained, this student is variant (a)
        c = {**c, "ablation": "a", **{k: d[k] for k in PRETRAIN_ONLY}}
    horizon = int(c["horizon"])
    frames = None if c["frames"] is None or int(c["frames"]) == horizon else int(c["frames"])
    return Variant(
        str(c["ablation"]), float(c["recon_weight"]), str(c["recon_frame"]), horizon, frames, str(c["encoding"])
    )


# the paper's defaults: the full JVPM, lambda 1, first frame, 17 frames, 3D VAE over the clip
D = Variant("d", 1.0, "first", 17, None)
BASE = D._replace(ablation="a")  # no future guidance: the wo/ JVPM student (Tab. 5 (a), Tab. 4's wo/ JVPM)

# --- the paper's numbers (FutureVLA.tex), FutureVLA-GT (GR00T-style head), SimplerEnv WidowX -----------------------
WIDOWX = (
    "SimplerEnv WidowX robot (Bridge), FutureVLA-GT (GR00T-style flow head) at the paper's scale (Qwen3-VL-4B student, "
    "frozen Wan2.2 VAE): success % per task (the values are multiples of 1/24: 24 episodes per task). Not ManiSkill: "
    "compare the order of the variants, not the numbers."
)
COLUMNS = ("Put Spoon", "Put Carrot", "Stack Cube", "Put Eggplant", "Avg.")
WO_JVPM = (79.2, 58.3, 20.8, 91.7, 62.5)  # Tab. 4 "FutureVLA-GT wo/ JVPM", the same numbers as Tab. 5 (a)
FULL = (
    83.3,
    75.0,
    29.2,
    100.0,
    71.9,
)  # Tab. 4 w/ JVPM = Tab. 5 (d) = Tab. 11 lambda 1 = Tab. 13 first frame (the defaults)
PAPER: dict[str, dict] = {
    "gating": {
        "source": "Tab. 5 (Joint Visuomotor Gate ablation)",
        "benchmark": WIDOWX,
        "columns": COLUMNS,
        "rows": {
            BASE: WO_JVPM,
            D._replace(ablation="b"): (66.7, 54.2, 16.7, 95.8, 58.4),
            D._replace(ablation="c"): (66.7, 62.5, 37.5, 95.8, 65.6),
            D: FULL,
        },
    },
    "lambda": {
        "source": "Tab. 11 (reconstruction weight lambda); wo/ JVPM row: Tab. 4",
        "benchmark": WIDOWX,
        "columns": COLUMNS,
        "rows": {
            BASE: WO_JVPM,
            D._replace(recon_weight=0.5): (70.8, 75.0, 29.2, 95.8, 67.7),
            D: FULL,
            D._replace(recon_weight=1.5): (79.2, 70.8, 29.2, 100.0, 69.8),
        },
    },
    "recon_frame": {
        "source": "Tab. 13 (reconstruction target); wo/ JVPM row: Tab. 4",
        "benchmark": WIDOWX,
        "columns": COLUMNS,
        "rows": {BASE: WO_JVPM, D: FULL, D._replace(recon_frame="last"): (75.0, 75.0, 29.2, 95.8, 68.8)},
    },
    "encoding": {
        "source": "Tab. 12 (video encoding strategy); wo/ JVPM row: Tab. 4",
        "benchmark": WIDOWX,
        "columns": COLUMNS,
        "rows": {BASE: WO_JVPM, D._replace(encoding="per_frame"): (79.2, 62.5, 20.8, 95.8, 64.6), D: FULL},
        "claims": "Tab. 12's per-frame row is a pretrained VQ-GAN applied to each frame, its tokens concatenated in "
        "time; ours encodes each frame with the same VAE on its own (its image mode), so only the joint temporal "
        "encoding differs. The paper also reports the training time per step: 3.53 s per-frame vs 3.28 s 3D VAE "
        "(ours: docs/analyses.md, from the trials' pretrain stage times).",
    },
    "frames": {
        "source": "Fig. 4 (frame density, indices of Tab. 16) and Fig. 5 (horizon); the 17/17 row: Tab. 5 (d); "
        "wo/ JVPM row: Tab. 4",
        "benchmark": WIDOWX,
        "columns": COLUMNS,
        "rows": {BASE: WO_JVPM, D: FULL},
        "claims": "Fig. 4 and Fig. 5 are plots whose values are not in the paper's source, so only what its text says "
        "is given: success falls as the 17-frame window is sampled more sparsely (17 > 9 > 5 > 2 frames; "
        "2 frames are indices 1,1,17,17,17, 5 are 1,6,10,14,17, 9 are the odd ones, Tab. 16), and rises "
        "from a 9- to a 17-frame horizon, then falls at 21 (the action chunk is 16 steps).",
    },
}


@dataclass(frozen=True)
class Table:
    name: str
    title: str
    knobs: tuple[str, ...]  # what it varies (the row labels show these; other non-default knobs are marked)
    expected: tuple[Variant, ...]  # the variants its launcher trains, in the paper's order


TABLES: dict[str, Table] = {
    "gating": Table(
        "gating",
        "Joint Visuomotor Gate variants (a)-(d)",
        ("ablation",),
        (BASE, D._replace(ablation="b"), D._replace(ablation="c"), D),
    ),
    "lambda": Table(
        "lambda",
        "reconstruction weight lambda",
        ("recon_weight",),
        (BASE, D._replace(recon_weight=0.5), D, D._replace(recon_weight=1.5)),
    ),
    "recon_frame": Table(
        "recon_frame",
        "reconstruction target: first vs last frame",
        ("recon_frame",),
        (BASE, D, D._replace(recon_frame="last")),
    ),
    "encoding": Table(
        "encoding",
        "video encoding: each frame on its own vs the 3D VAE over the clip",
        ("encoding",),
        (BASE, D._replace(encoding="per_frame"), D),
    ),
    "frames": Table(
        "frames",
        "frame density (17-frame window) and horizon",
        ("horizon", "frames"),
        (
            BASE,
            D._replace(frames=2),
            D._replace(frames=5),
            D._replace(frames=9),
            D,
            D._replace(horizon=9),
            D._replace(horizon=13),
            D._replace(horizon=21),
        ),
    ),
}

GATING = {
    "a": "(a) no future guidance (wo/ JVPM)",
    "b": "(b) motor tokens only",
    "c": "(c) split + reconstruction, no gate",
    "d": "(d) full JVPM (gated)",
}


def label(key: Variant | str, table: str) -> str:
    """The row's name in ``table``: its own knobs, then any other knob that is not at its default, in brackets."""
    if not isinstance(key, Variant):
        return ROW_NAMES.get(key, key)
    if key.ablation == "a":
        main = GATING["a"] if table == "gating" else "wo/ JVPM (no future guidance, Tab. 5 (a))"
        own = ("ablation",)
    elif table == "gating":
        main, own = GATING.get(key.ablation, key.ablation), ("ablation",)
    elif table == "lambda":
        main, own = f"lambda = {key.recon_weight:g}", ("recon_weight",)
    elif table == "recon_frame":
        main, own = f"{key.recon_frame}-frame target", ("recon_frame",)
    elif table == "encoding":
        main = "each frame encoded on its own" if key.encoding == "per_frame" else "3D VAE over the clip"
        own = ("encoding",)
    else:
        main = f"horizon {key.horizon}, " + (f"{key.frames} frames" if key.frames else "all frames")
        own = ("horizon", "frames")
    extra = [
        f"{k}={getattr(key, k) if k != 'recon_weight' else f'{key.recon_weight:g}'}"
        for k in KNOBS
        if k not in own and getattr(key, k) != getattr(D, k) and not (key.ablation == "a" and k in PRETRAIN_ONLY)
    ]
    return main + (f" [{', '.join(extra)}]" if extra else "")


# --- reading the sweeps ---------------------------------------------------------------------------------------------
@dataclass
class Sample:
    """One evaluated row of one trial: ``key`` (a :class:`Variant`, or the reference / demonstrator) at a training
    seed."""

    key: Variant | str
    seed: int
    tasks: dict[str, tuple[int, int]]  # task -> (successes, episodes)
    max_steps: dict | None
    source: str

    @property
    def overall(self) -> tuple[int, int]:
        return sum(s for s, _ in self.tasks.values()), sum(n for _, n in self.tasks.values())


@dataclass
class Trials:
    samples: list[Sample] = field(default_factory=list)
    unfinished: list[dict] = field(default_factory=list)  # {"source", "config", "seed", "reason"}
    configs: list[tuple[str, dict]] = field(default_factory=list)  # (source, config) of every finished trial
    # (source, the summary's machine) of every finished trial; None: a summary from before the pipeline recorded it
    machines: list[tuple[str, dict | None]] = field(default_factory=list)
    directories: list[str] = field(default_factory=list)


def hydra_dir(path: str | Path) -> Path:
    """A sweep's Hydra directory (``sweeps/NAME/hydra``) from it or from the sweep's own directory (``sweeps/NAME``)."""
    p = Path(path)
    return p / "hydra" if (p / "hydra").is_dir() else p


def sweep_home(path: str | Path) -> Path:
    p = hydra_dir(path)
    return p.parent if p.name == "hydra" else p


def _parse(value: str):
    import yaml

    try:
        return yaml.safe_load(value)
    except yaml.YAMLError:
        return value


def counts_of(summary: dict, name: str, config: dict) -> dict[str, tuple[int, int]]:
    """Per task ``(successes, episodes)`` of row ``name``: the recorded counts, or (summaries from before the pipeline
    recorded them) the success rate times ``eval_episodes`` per task."""
    recorded = summary.get("counts", {}).get(name)
    if recorded:
        return {t: (int(c[0]), int(c[1])) for t, c in recorded.items() if t != "overall"}
    n = int(config["eval_episodes"])
    return {t: (round(rate * n), n) for t, rate in summary["success"][name].items() if t != "overall"}


def load_trials(sweep_dirs: list[str | Path]) -> Trials:
    from fvla_rl.runs.sweeps import summarize

    defaults, out = pipeline_defaults(), Trials()
    for d in sweep_dirs:
        hd = hydra_dir(d)
        out.directories.append(str(hd))
        for row in summarize(hd):  # FileNotFoundError with what to give when it holds no trials
            source = f"{hd} trial {row['trial']}"
            summary_path = Path(row["run_dir"]) / "summary.json" if row["run_dir"] else None
            if row["status"] == "ok" and summary_path is not None and summary_path.exists():
                summary = json.loads(summary_path.read_text())
                config = {**defaults, **summary["config"]}
                out.configs.append((source, config))
                out.machines.append((source, summary.get("machine")))
                for name in summary.get("success", {}):
                    key = variant_of(config, name) if name in ("jvpm", "wo_jvpm") else name
                    if name in ("jvpm", "wo_jvpm", REFERENCE, DEMONSTRATOR):
                        out.samples.append(
                            Sample(
                                key,
                                int(config["seed"]),
                                counts_of(summary, name, config),
                                summary.get("max_steps"),
                                source,
                            )
                        )
                continue
            overrides = {k: _parse(v) for k, v in row["overrides"].items() if k in defaults}
            config = {**defaults, **overrides}
            reason = (
                f"failed: {row['error']}"
                if row["status"] == "failed"
                else "running or killed"
                if row["status"] != "ok"
                else f"finished without a pipeline summary.json (run directory {row['run_dir']})"
            )
            out.unfinished.append({"source": source, "config": config, "seed": int(config["seed"]), "reason": reason})
    return out


def expected_keys(config: dict) -> list[Variant | str]:
    """The rows a pipeline trial with this config evaluates (what an unfinished trial would have given)."""
    keys: list[Variant | str] = []
    if config.get("ablation", "d") != "a":
        keys.append(variant_of(config, "jvpm"))
    if config.get("baseline", True) or config.get("ablation") == "a":
        keys.append(variant_of(config, "wo_jvpm"))
    if config.get("references", True):
        keys += [REFERENCE, DEMONSTRATOR]
    return keys


# --- the table --------------------------------------------------------------------------------------------------
def rate_cell(s: int, n: int) -> dict:
    lo, hi = wilson_interval(s, n)
    return {"successes": s, "episodes": n, "success_rate": s / n if n else None, "ci95": [lo, hi]}


def pool(samples: list[Sample]) -> dict:
    """Success per task and overall summed over ``samples`` (one per seed) with 95% Wilson intervals, each seed's
    overall success, their spread, and the episode limits."""
    tasks = sorted({t for s in samples for t in s.tasks})
    pooled = {
        t: rate_cell(
            sum(s.tasks[t][0] for s in samples if t in s.tasks), sum(s.tasks[t][1] for s in samples if t in s.tasks)
        )
        for t in tasks
    }
    overall = rate_cell(sum(s.overall[0] for s in samples), sum(s.overall[1] for s in samples))
    per_seed = {
        s.seed: {
            "success_rate": s.overall[0] / s.overall[1] if s.overall[1] else None,
            "successes": s.overall[0],
            "episodes": s.overall[1],
            "tasks": {t: c[0] / c[1] if c[1] else None for t, c in s.tasks.items()},
            "source": s.source,
        }
        for s in sorted(samples, key=lambda s: s.seed)
    }
    rates = [v["success_rate"] for v in per_seed.values() if v["success_rate"] is not None]
    spread = (
        {
            "min": min(rates),
            "max": max(rates),
            "mean": statistics.fmean(rates),
            "sd": statistics.stdev(rates) if len(rates) > 1 else None,
        }
        if rates
        else None
    )
    limits = sorted({f"{t}: {v}" for s in samples for t, v in (s.max_steps or {}).items()})
    return {"tasks": pooled, "overall": overall, "per_seed": per_seed, "spread": spread, "max_steps": limits}


def add_versus_base(keyed: list[tuple[Variant | str, dict]]) -> None:
    """Each trained variant's and the reference's pooled overall success against row (a) at the same clip strategy
    (what that trial's wo/ JVPM students are, :func:`variant_of`): ``vs_a`` = :func:`difference` (None without both
    rows)."""
    by_key = dict(keyed)
    for key, r in keyed:
        trained = key == REFERENCE or (isinstance(key, Variant) and key.ablation != "a")
        base = by_key.get(variant_of(key._asdict(), student="wo_jvpm") if isinstance(key, Variant) else BASE)
        ok = trained and r["overall"] and base and base["overall"]
        r["vs_a"] = difference(base["overall"], r["overall"]) if ok else None


def infer_table(keys: list[Variant]) -> str:
    """The table whose knob the trials vary (variant (a) aside, which every launcher adds)."""
    trained = [k for k in keys if k.ablation != "a"]
    varies = [
        name
        for name, knobs in (
            ("gating", ("ablation",)),
            ("lambda", ("recon_weight",)),
            ("recon_frame", ("recon_frame",)),
            ("frames", ("horizon", "frames")),
            ("encoding", ("encoding",)),
        )
        if any(len({getattr(k, knob) for k in trained}) > 1 for knob in knobs)
    ]
    if len(varies) != 1:
        raise ValueError(
            f"cannot tell which table these trials make (they vary {varies or 'nothing'} besides variant (a)): "
            f"give --table {{{','.join(TABLES)}}}"
        )
    return varies[0]


def shared_settings(variants: list[Variant], spec: Table) -> dict:
    """The knobs outside ``spec``'s own that every trained variant (all but (a)) sets to one value other than the
    paper's default: e.g. the long recipe's ``recon_weight=0.5`` for every trial of a gating or frames sweep. Empty
    when there is none or the trials disagree (then each row shows its own setting in its label)."""
    trained = {k for k in variants if k.ablation != "a"}
    if not trained:
        return {}
    shared = {}
    for knob in KNOBS:
        values = {getattr(k, knob) for k in trained}
        if knob not in spec.knobs and len(values) == 1 and (v := values.pop()) != getattr(D, knob):
            shared[knob] = v
    return shared


def rebased(spec: Table, paper: dict, shared: dict) -> tuple[Table, dict]:
    """``spec``'s expected variants and ``paper``'s rows moved to the ``shared`` settings (what row (a) never sees, a
    pretrain-only knob, stays as it is for it), so the trials' rows are the table's rows and not extra ones."""

    def move(key):
        if not isinstance(key, Variant):
            return key
        return key._replace(**{k: v for k, v in shared.items() if not (key.ablation == "a" and k in PRETRAIN_ONLY)})

    spec = Table(spec.name, spec.title, spec.knobs, tuple(move(k) for k in spec.expected))
    return spec, {**paper, "rows": {move(k): v for k, v in paper["rows"].items()}}  # the values stay the paper's


# what makes two machines train differently (fvla_rl.machine): the CPU and the kernels torch picks, torch, the GPU
MACHINE_KEYS = ("cpu", "cpu_family", "cpu_model", "cpu_capability", "torch", "cuda")


def machine_warnings(machines: list[tuple[str, dict | None]]) -> list[str]:
    """A warning when the trials ran on machines that differ in :data:`MACHINE_KEYS`: on one machine the code trains
    bit-identical students, across machines a student can move as much as with another training seed (docs/stack.md
    "Determinism across machines"). Trials from before the pipeline recorded its machine are counted, not guessed."""
    kinds = Counter(", ".join(f"{k}={m.get(k)}" for k in MACHINE_KEYS) for _, m in machines if m)
    unrecorded = sum(1 for _, m in machines if not m)
    if len(kinds) < 2:
        return []
    listed = "; ".join(f"{kind} ({n} trial{'s' * (n > 1)})" for kind, n in sorted(kinds.items()))
    unknown = f"; {unrecorded} trial(s) record no machine" if unrecorded else ""
    return [
        f"the trials ran on {len(kinds)} kinds of machine ({listed}{unknown}): a machine change can move a student as "
        'much as a training seed, so compare rows within one machine (docs/stack.md "Determinism across machines")'
    ]


def build_table(trials: Trials, table: str | None = None) -> dict:
    """Group ``trials`` by variant over training seeds: the table as a JSON-ready dict (``format_markdown`` prints
    it)."""
    variants = [s.key for s in trials.samples if isinstance(s.key, Variant)]
    variants += [k for u in trials.unfinished for k in expected_keys(u["config"]) if isinstance(k, Variant)]
    table = table or infer_table(variants)
    if table not in TABLES:
        raise ValueError(f"--table must be one of {sorted(TABLES)}, got {table!r}")
    spec, paper = TABLES[table], PAPER[table]
    warnings = []
    shared = shared_settings(variants, spec)
    if shared:
        spec, paper = rebased(spec, paper, shared)
        warnings.append(
            "every trained variant ran at "
            + ", ".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in shared.items())
            + f" (the paper's default: {', '.join(f'{k}={getattr(D, k)}' for k in shared)}): the table's rows are "
            "at that setting, its own knobs varied from there; the paper's column is at its defaults"
        )
    groups: dict[Variant | str, dict[int, Sample]] = {}
    for s in trials.samples:
        slot = groups.setdefault(s.key, {})
        seed = 0 if s.key == DEMONSTRATOR else s.seed  # untrained: one evaluation, whatever the seed
        if seed in slot:
            if s.key == DEMONSTRATOR:
                if s.overall != slot[seed].overall:
                    warnings.append(
                        "the demonstrator's repeated evaluations differ "
                        f"({slot[seed].overall[0]}/{slot[seed].overall[1]} "
                        f"in {slot[seed].source}, {s.overall[0]}/{s.overall[1]} in {s.source}): the first is shown"
                    )
            else:
                warnings.append(
                    f"{label(s.key, table)}, seed {s.seed}: a second evaluation ({s.source}) ignored, "
                    f"{slot[seed].source} kept (one sample per variant and seed)"
                )
            continue
        slot[seed] = s
    seeds = sorted({s.seed for s in trials.samples} | {u["seed"] for u in trials.unfinished})
    pending: dict[tuple, str] = {}
    for u in trials.unfinished:
        for k in expected_keys(u["config"]):
            pending.setdefault((k, u["seed"]), f"{u['reason']} ({u['source']})")
    order = list(spec.expected) + sorted(
        (k for k in groups if isinstance(k, Variant) and k not in spec.expected), key=str
    )
    order += [k for k in (DEMONSTRATOR, REFERENCE) if k in groups or any(k == key for key, _ in pending)]
    if not any(k in groups or any(k == key for key, _ in pending) for k in (DEMONSTRATOR, REFERENCE)):
        warnings.append(
            "no reference rows (demonstrator, reference CNN): the launchers' base sweep (ablation=a references=true) "
            "gives them; without them the rows cannot be read against what this data allows"
        )
    rows, missing, keyed = [], [], []
    for key in order:
        got = groups.get(key, {})
        if not got and not any(k == key for k, _ in pending):
            missing.append(
                {"variant": label(key, table), "seed": None, "reason": "no trial of it in the given sweep directories"}
            )
        elif key == DEMONSTRATOR and not got:  # one evaluation, whichever trial would have given it
            missing.append(
                {
                    "variant": label(key, table),
                    "seed": None,
                    "reason": next(r for (k, _), r in pending.items() if k == key),
                }
            )
        elif key != DEMONSTRATOR:
            missing += [
                {
                    "variant": label(key, table),
                    "seed": seed,
                    "reason": pending.get((key, seed), "no trial of it in the given sweep directories"),
                }
                for seed in seeds
                if seed not in got
            ]
        row = {
            "key": key._asdict() if isinstance(key, Variant) else key,
            "label": label(key, table),
            "seeds": sorted(got) if key != DEMONSTRATOR else [],
            "expected_seeds": [] if key == DEMONSTRATOR else seeds,
            "paper": list(paper["rows"][key]) if key in paper["rows"] else None,
        }
        row.update(
            pool(list(got.values()))
            if got
            else {"tasks": {}, "overall": None, "per_seed": {}, "spread": None, "max_steps": []}
        )
        rows.append(row)
        keyed.append((key, row))
    add_versus_base(keyed)
    limits = {lim for r in rows for lim in r["max_steps"]}
    if len({lim.split(":")[0] for lim in limits}) < len(limits):
        warnings.append(
            f"the rows were measured at different episode limits ({sorted(limits)}): they are not comparable"
        )
    for setting in COMPARED:
        used = USED_WHEN.get(setting, lambda c: True)
        values = {json.dumps(c.get(setting), sort_keys=True) for _, c in trials.configs if used(c)}
        if len(values) > 1:
            warnings.append(f"trials differ in {setting} ({', '.join(sorted(values))}): their rows are not comparable")
    warnings += machine_warnings(trials.machines)
    tasks = sorted({t for r in rows for t in r["tasks"]})
    eval_episodes = sorted({c["eval_episodes"] for _, c in trials.configs})
    unfinished = [{"source": u["source"], "seed": u["seed"], "reason": u["reason"]} for u in trials.unfinished]
    return {
        "table": table,
        "title": spec.title,
        "sweeps": trials.directories,
        "tasks": tasks,
        "seeds": seeds,
        "eval_episodes_per_task": eval_episodes,
        "rows": rows,
        "missing": missing,
        "unfinished": unfinished,
        "warnings": warnings,
        "paper": {
            "source": paper["source"],
            "benchmark": paper["benchmark"],
            "columns": list(paper["columns"]),
            "rows": [{"label": label(k, table), "values": list(v)} for k, v in PAPER[table]["rows"].items()],
            "claims": paper.get("claims"),
        },
        "ours": OURS,
    }


OURS = (
    "ManiSkill3 at this repository's scale: closed-loop success of each row's policy on the same held-out test seeds "
    "(evaluate's 100000.. for every trial, whatever its training seed), pooled over the training seeds with a 95% "
    "Wilson interval. The interval treats the pooled episodes as independent; the per-seed rates and their spread show "
    "how far training seeds alone move a variant. Two variants differ when their intervals do not overlap; read each "
    "against the reference CNN (what this data and evaluator allow a plain policy) and the demonstrator (the ceiling)."
)


def _pct(x: float | None) -> str:
    return "" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.0%}"


def _cell(c: dict | None) -> str:
    if not c or not c["episodes"]:
        return "-"
    return f"{c['success_rate']:.0%} [{c['ci95'][0]:.0%}, {c['ci95'][1]:.0%}] {c['successes']}/{c['episodes']}"


def format_markdown(t: dict) -> str:
    paper = t["paper"]
    lines = [
        f"# Ablation `{t['table']}`: {t['title']}, beside the paper's {paper['source']}",
        "",
        f"Ours: {t['ours']} Tasks {', '.join(t['tasks']) or '-'}; "
        f"{'/'.join(map(str, t['eval_episodes_per_task'])) or '?'} "
        f"test episodes per task and trial; training seeds {', '.join(map(str, t['seeds'])) or '-'}. "
        f"Sweeps: {', '.join(t['sweeps'])}.",
        "",
    ]
    head = [
        "variant",
        "seeds",
        *t["tasks"],
        "overall (pooled)",
        "per seed (overall)",
        "spread",
        "vs (a): points, Fisher p",
        "limit",
        f"paper {paper['columns'][-1]}",
    ]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in t["rows"]:
        seeds = "-" if r["key"] == DEMONSTRATOR else f"{len(r['seeds'])}/{len(r['expected_seeds'])}"
        per_seed = (
            ", ".join(f"s{s}: {_pct(v['success_rate'])}" for s, v in r["per_seed"].items())
            if r["key"] != DEMONSTRATOR
            else ""
        )
        sp = r["spread"]
        spread = (
            "-"
            if not sp or r["key"] == DEMONSTRATOR
            else (
                f"{sp['min']:.0%}-{sp['max']:.0%}" + (f", sd {100 * sp['sd']:.1f} pp" if sp["sd"] is not None else "")
            )
        )
        limits = ", ".join(sorted({lim.split(": ")[1] for lim in r["max_steps"]})) or "-"
        cells = [
            r["label"],
            seeds,
            *(_cell(r["tasks"].get(task)) for task in t["tasks"]),
            _cell(r["overall"]),
            per_seed,
            spread,
            "-" if not r.get("vs_a") else f"{r['vs_a']['points']:+.0f}, p {r['vs_a']['fisher_p']:.2g}",
            limits,
            "" if r["paper"] is None else f"{r['paper'][-1]:.1f}",
        ]
        cells[len(t["tasks"]) + 3] = cells[len(t["tasks"]) + 3] or "-"
        lines.append("| " + " | ".join(cells) + " |")
    lines += [
        "",
        f"Paper, {paper['source']}: {paper['benchmark']}",
        "",
        "| variant | " + " | ".join(paper["columns"]) + " |",
        "|" + "---|" * (len(paper["columns"]) + 1),
    ]
    lines += ["| " + r["label"] + " | " + " | ".join(f"{v:.1f}" for v in r["values"]) + " |" for r in paper["rows"]]
    if paper.get("claims"):
        lines += ["", paper["claims"]]
    if t["missing"]:
        lines += ["", "Missing (a row's seeds that gave no result):"] + [
            f"- {m['variant']}" + ("" if m["seed"] is None else f", seed {m['seed']}") + f": {m['reason']}"
            for m in t["missing"]
        ]
    if t["warnings"]:
        lines += ["", "Warnings:"] + [f"- {w}" for w in t["warnings"]]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    from fvla_rl.atomic import atomic_write_json, atomic_write_text

    p = argparse.ArgumentParser(
        prog="fvla ablation-table",
        description="one of the paper's ablation tables from pipeline sweeps (variants x training seeds), "
        "beside the paper's numbers; writes ablation.md and ablation.json",
    )
    p.add_argument(
        "sweep_dirs",
        nargs="+",
        metavar="SWEEP_DIR",
        help="sweep directories (sweeps/NAME or its hydra/), e.g. the launcher's base sweep and its variants' sweep(s)",
    )
    p.add_argument("--table", choices=sorted(TABLES), help="which table (default: the one whose knob the trials vary)")
    p.add_argument("--json", action="store_true", help="print the table as JSON instead of markdown")
    p.add_argument(
        "--out", help="directory for ablation.md / ablation.json (default: the first SWEEP_DIR's sweep directory)"
    )
    a = p.parse_args(argv)
    try:
        table = build_table(load_trials(a.sweep_dirs), a.table)
    except (FileNotFoundError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    out = Path(a.out) if a.out else sweep_home(a.sweep_dirs[0])
    out.mkdir(parents=True, exist_ok=True)
    text = format_markdown(table)
    atomic_write_text(out / "ablation.md", text)
    atomic_write_json(out / "ablation.json", table)
    print(json.dumps(table, indent=1) if a.json else text)
    if not a.json:
        print(f"written: {out / 'ablation.md'}, {out / 'ablation.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
