"""`fvla ablation-table` on hand-made sweep directories: fake pipeline trials (the job directory's overrides and
trial.json, the trial's summary.json written by the pipeline's own make_summary), no training."""

import json
import statistics

import pytest

from fvla_rl.collectors.evaluation import fisher_exact, wilson_interval
from fvla_rl.analysis.ablation import (
    BASE,
    D,
    FULL,
    PAPER,
    WO_JVPM,
    build_table,
    format_markdown,
    infer_table,
    label,
    load_trials,
    main,
    variant_of,
)
from fvla_rl.stages.pipeline import PipelineConfig, make_summary

TASKS = ("PickCube-v1", "PushCube-v1")


def result(counts: dict[str, tuple[int, int]], limit: int = 100) -> dict:
    """An evaluate result (``fvla_rl.collectors.evaluation.summarize``'s shape) with these per-task counts."""

    def cell(s, n):
        return {
            "success_rate": s / n,
            "successes": s,
            "episodes": n,
            "ci95": list(wilson_interval(s, n)),
            "mean_length": 50.0,
        }

    tasks = {t: cell(*c) for t, c in counts.items()}
    s, n = sum(c[0] for c in counts.values()), sum(c[1] for c in counts.values())
    return {"tasks": tasks, "overall": cell(s, n), "max_steps": {t: limit for t in counts}}


def trial(
    sweep, num: int, rows: dict | None, status: str = "ok", error: str | None = None, legacy: bool = False, **knobs
):
    """Job ``num`` of the sweep directory ``sweep`` (its ``hydra/`` and ``trial_<num>/``), a pipeline trial with
    ``knobs`` (PipelineConfig fields) that evaluated ``rows`` ({row name: {task: (successes, episodes)}});
    ``rows=None``: no summary (a failed or running trial). ``legacy``: a summary.json from before the pipeline recorded
    counts."""
    job, root = sweep / "hydra" / str(num), sweep / f"trial_{num}"
    (job / ".hydra").mkdir(parents=True)
    overrides = [f"root={sweep}/trial_${{hydra:job.num}}", "store=/data/store"] + [
        f"{k}={'null' if v is None else str(v).lower() if isinstance(v, bool) else v}" for k, v in knobs.items()
    ]
    (job / ".hydra" / "overrides.yaml").write_text("".join(f"- {o}\n" for o in overrides))
    if status == "running":
        return
    if rows is None:
        (job / "trial.json").write_text(json.dumps({"status": "failed", "error": error}))
        return
    cfg = PipelineConfig(root=str(root), store="/data/store", **knobs)
    summary = make_summary(cfg, {}, {name: result(c) for name, c in rows.items()})
    if legacy:
        del summary["counts"], summary["student"]
    root.mkdir(parents=True)
    (root / "summary.json").write_text(json.dumps(summary))
    (job / "trial.json").write_text(
        json.dumps({"status": "ok", "objective": summary.get("objective"), "run_dir": str(root)})
    )


def two(pick: int, push: int, n: int = 10) -> dict:
    return {"PickCube-v1": (pick, n), "PushCube-v1": (push, n)}


@pytest.fixture
def gating(tmp_path):
    """The gating launcher's two sweeps: base (ablation=a with the reference rows) x seeds 0-2, variants b, c, d x
    seeds 0-2 with (c, seed 2) failed and (d, seed 1) never started (no job directory)."""
    base, var = tmp_path / "gating_base", tmp_path / "gating"
    for i, seed in enumerate((0, 1, 2)):
        trial(
            base,
            i,
            {"demonstrator": two(9, 10), "reference": two(0, 4 + seed), "wo_jvpm": two(0, seed)},
            ablation="a",
            seed=seed,
        )
    pushes = {"b": (2, 4, 3), "c": (1, 1, None), "d": (5, None, 7)}
    num = 0
    for letter, per_seed in pushes.items():
        for seed, push in enumerate(per_seed):
            if letter == "c" and seed == 2:
                trial(
                    var,
                    num,
                    None,
                    error="RuntimeError: boom",
                    ablation=letter,
                    seed=seed,
                    baseline=False,
                    references=False,
                )
            elif push is not None:
                trial(var, num, {"jvpm": two(0, push)}, ablation=letter, seed=seed, baseline=False, references=False)
            num += 1
    return base, var


def test_trials_group_by_variant_over_seeds_with_pooled_counts_wilson_intervals_and_spread(gating):
    t = build_table(load_trials(list(gating)))  # the table is inferred: the trials vary the ablation letter
    assert t["table"] == "gating" and t["seeds"] == [0, 1, 2] and t["tasks"] == list(TASKS)
    rows = {r["label"]: r for r in t["rows"]}
    assert list(rows) == [
        "(a) no future guidance (wo/ JVPM)",
        "(b) motor tokens only",
        "(c) split + reconstruction, no gate",
        "(d) full JVPM (gated)",
        "demonstrator (ceiling)",
        "reference CNN",
    ]
    b = rows["(b) motor tokens only"]
    assert b["seeds"] == [0, 1, 2]
    assert b["tasks"]["PushCube-v1"]["successes"] == 9 and b["tasks"]["PushCube-v1"]["episodes"] == 30
    assert b["tasks"]["PushCube-v1"]["ci95"] == list(wilson_interval(9, 30))
    assert (b["overall"]["successes"], b["overall"]["episodes"]) == (9, 60) and b["overall"]["ci95"] == list(
        wilson_interval(9, 60)
    )
    assert [v["success_rate"] for v in b["per_seed"].values()] == [2 / 20, 4 / 20, 3 / 20]
    assert b["spread"]["min"] == 0.1 and b["spread"]["max"] == 0.2
    assert b["spread"]["sd"] == pytest.approx(statistics.stdev([0.1, 0.2, 0.15]))
    assert b["max_steps"] == ["PickCube-v1: 100", "PushCube-v1: 100"]
    # variant (a) is the base sweep's wo/ JVPM students; the reference is trained per seed and pooled like a variant
    assert rows["(a) no future guidance (wo/ JVPM)"]["overall"]["successes"] == 0 + 1 + 2
    assert (
        rows["reference CNN"]["overall"]["successes"] == 4 + 5 + 6
        and rows["reference CNN"]["overall"]["episodes"] == 60
    )
    # the demonstrator is not trained: one evaluation of the test seeds, not three pooled copies
    assert (
        rows["demonstrator (ceiling)"]["overall"]["episodes"] == 20
        and rows["demonstrator (ceiling)"]["spread"]["sd"] is None
    )
    # the paper's numbers beside ours: Tab. 5, per variant
    assert rows["(d) full JVPM (gated)"]["paper"] == list(FULL) and rows["(a) no future guidance (wo/ JVPM)"][
        "paper"
    ] == list(WO_JVPM)
    assert rows["(b) motor tokens only"]["paper"][-1] == 58.4 and rows["reference CNN"]["paper"] is None
    # every trained row against (a), pooled: (d) 12/40 (seeds 0 and 2) against 3/60, the reference 15/60
    d, ref = rows["(d) full JVPM (gated)"]["vs_a"], rows["reference CNN"]["vs_a"]
    assert d["points"] == pytest.approx(100 * (12 / 40 - 3 / 60)) and d["fisher_p"] == fisher_exact(3, 60, 12, 40)
    assert ref["points"] == pytest.approx(100 * (15 / 60 - 3 / 60)) and ref["fisher_p"] == fisher_exact(3, 60, 15, 60)
    assert rows["(a) no future guidance (wo/ JVPM)"]["vs_a"] is None and rows["demonstrator (ceiling)"]["vs_a"] is None
    assert f"| +25, p {d['fisher_p']:.2g} |" in format_markdown(t)
    assert t["paper"]["source"].startswith("Tab. 5") and "SimplerEnv WidowX" in t["paper"]["benchmark"]


def test_a_failed_trial_and_a_trial_that_never_ran_are_reported_as_missing_seeds(gating):
    t = build_table(load_trials(list(gating)), "gating")
    rows = {r["label"]: r for r in t["rows"]}
    assert rows["(c) split + reconstruction, no gate"]["seeds"] == [0, 1]
    assert rows["(c) split + reconstruction, no gate"]["overall"]["episodes"] == 40  # pooled over the seeds it has
    assert rows["(d) full JVPM (gated)"]["seeds"] == [0, 2]
    missing = {(m["variant"], m["seed"]): m["reason"] for m in t["missing"]}
    assert set(missing) == {("(c) split + reconstruction, no gate", 2), ("(d) full JVPM (gated)", 1)}
    assert missing["(c) split + reconstruction, no gate", 2].startswith("failed: RuntimeError: boom (")
    assert "no trial" in missing["(d) full JVPM (gated)", 1]
    md = format_markdown(t)
    assert "| (c) split + reconstruction, no gate | 2/3 |" in md and "seed 2: failed: RuntimeError: boom" in md
    assert "Put Eggplant" in md and "| (b) motor tokens only | 66.7 | 54.2 | 16.7 | 95.8 | 58.4 |" in md
    assert "Not ManiSkill" in md


def test_a_running_trial_is_reported_with_its_seed(tmp_path):
    sweep = tmp_path / "lam"
    trial(sweep, 0, {"jvpm": two(1, 2)}, recon_weight=0.5, seed=0, baseline=False, references=False)
    trial(sweep, 1, {"jvpm": two(0, 3)}, recon_weight=1.5, seed=0, baseline=False, references=False)
    trial(sweep, 2, None, status="running", recon_weight=1.5, seed=1, baseline=False, references=False)
    t = build_table(load_trials([sweep / "hydra"]))  # the hydra directory itself works too
    assert t["table"] == "lambda" and t["seeds"] == [0, 1]
    missing = {(m["variant"], m["seed"]): m["reason"] for m in t["missing"]}
    assert missing["lambda = 1.5", 1].startswith("running or killed") and missing["lambda = 0.5", 1].startswith(
        "no trial"
    )
    assert ("lambda = 1", None) in missing  # the default variant the launcher trains: none here
    assert any("reference rows" in w for w in t["warnings"])
    assert {r["label"]: r["paper"] for r in t["rows"]}["lambda = 0.5"][-1] == 67.7


def test_summaries_without_counts_are_pooled_from_rates_and_a_duplicate_seed_is_kept_once(tmp_path):
    sweep = tmp_path / "lam"
    trial(
        sweep,
        0,
        {"jvpm": two(3, 4, n=5)},
        legacy=True,
        recon_weight=0.5,
        seed=0,
        eval_episodes=5,
        baseline=False,
        references=False,
    )
    trial(
        sweep, 1, {"jvpm": two(0, 0, n=5)}, recon_weight=0.5, seed=0, eval_episodes=5, baseline=False, references=False
    )
    trial(
        sweep, 2, {"jvpm": two(1, 1, n=8)}, recon_weight=1.5, seed=0, eval_episodes=8, baseline=False, references=False
    )
    t = build_table(load_trials([sweep]), "lambda")
    row = {r["label"]: r for r in t["rows"]}["lambda = 0.5"]
    assert (row["overall"]["successes"], row["overall"]["episodes"]) == (
        7,
        10,
    )  # the first trial's rates x eval_episodes
    assert any("seed 0: a second evaluation" in w for w in t["warnings"])
    assert any("differ in eval_episodes" in w for w in t["warnings"])


def test_trials_whose_students_trained_at_another_batch_are_warned_of(tmp_path):
    sweep = tmp_path / "sweeps" / "lambda"
    common = dict(seed=0, baseline=False, references=False)
    trial(sweep, 0, {"jvpm": two(1, 0)}, recon_weight=0.5, **common)  # from before the knob: the default batch
    trial(sweep, 1, {"jvpm": two(1, 0)}, recon_weight=1.5, align_batch_size=32, **common)
    t = build_table(load_trials([sweep]), "lambda")
    assert any("differ in align_batch_size (16, 32)" in w for w in t["warnings"])


def test_trials_from_other_machines_are_warned_of_and_unrecorded_ones_counted(tmp_path):
    sweep = tmp_path / "sweeps" / "lambda"
    common = dict(seed=0, baseline=False, references=False)
    for num, weight in enumerate((0.5, 1.0, 1.5)):
        trial(sweep, num, {"jvpm": two(1, 0)}, recon_weight=weight, **common)

    def machine_warnings():
        return [w for w in build_table(load_trials([sweep]), "lambda")["warnings"] if "machine" in w]

    assert not machine_warnings()  # one machine, this one, in every summary

    def rewrite(num, edit):
        path = sweep / f"trial_{num}" / "summary.json"
        summary = json.loads(path.read_text())
        edit(summary)
        path.write_text(json.dumps(summary))

    rewrite(1, lambda s: s["machine"].update(cpu_capability="AVX2", cpu_family=25))
    rewrite(2, lambda s: s.pop("machine"))  # a summary from before the pipeline recorded its machine
    (warning,) = machine_warnings()
    assert "on 2 kinds of machine" in warning and "cpu_capability=AVX2" in warning and "1 trial(s) record no" in warning


def test_a_setting_is_compared_only_among_the_trials_that_use_it(tmp_path):
    # the variants' trials train no reference and (a) no teacher: their reference / pretrain steps are not a difference
    base, var = tmp_path / "base", tmp_path / "lambda"
    trial(base, 0, {"reference": two(1, 5), "wo_jvpm": two(0, 3)}, seed=0, ablation="a", reference_steps=3300)
    trial(var, 0, {"jvpm": two(1, 4)}, seed=0, baseline=False, references=False, pretrain_steps=600)
    trial(var, 1, {"jvpm": two(1, 4)}, seed=0, baseline=False, references=False, recon_weight=1.5, pretrain_steps=600)
    assert not build_table(load_trials([base, var]), "lambda")["warnings"]
    trial(var, 2, {"jvpm": two(1, 4)}, seed=0, baseline=False, references=False, recon_weight=0.5, pretrain_steps=60)
    (warning,) = build_table(load_trials([base, var]), "lambda")["warnings"]
    assert "differ in pretrain_steps (60, 600)" in warning


def test_variants_are_the_knobs_that_reach_each_student():
    # every frame of a 17-frame window is the default strategy, however it was written
    assert variant_of({"horizon": 17, "frames": 17}) == variant_of({}) == D
    assert variant_of({"horizon": 9}).horizon == 9 and variant_of({"frames": 5}).frames == 5
    # the wo/ JVPM student of a lambda trial saw no teacher: it is variant (a) at the defaults (not "lambda 0.5")
    assert variant_of({"recon_weight": 0.5, "recon_frame": "last", "ablation": "c"}, "wo_jvpm") == BASE
    # ... but the clip strategy reaches it (its adapter has one query per motor token)
    assert variant_of({"horizon": 21}, "wo_jvpm") == BASE._replace(horizon=21)
    # Table 12's encoding reaches the teacher only: the wo/ JVPM student of a per-frame trial is variant (a)
    assert variant_of({"encoding": "per_frame"}) == D._replace(encoding="per_frame")
    assert variant_of({"encoding": "per_frame"}, "wo_jvpm") == BASE
    assert infer_table([BASE, D, D._replace(encoding="per_frame")]) == "encoding"
    assert label(D._replace(encoding="per_frame"), "encoding") == "each frame encoded on its own"


def test_the_frames_table_labels_density_and_horizon_and_states_what_the_paper_gives(tmp_path):
    sweep = tmp_path / "frames"
    for i, (h, f) in enumerate(((17, 2), (17, 17), (9, None))):
        trial(sweep, i, {"jvpm": two(0, i)}, horizon=h, frames=f, seed=0, baseline=False, references=False)
    t = build_table(load_trials([sweep]))
    assert t["table"] == "frames"
    rows = {r["label"]: r for r in t["rows"]}
    assert rows["horizon 17, all frames"]["overall"]["successes"] == 1 and rows["horizon 17, all frames"][
        "paper"
    ] == list(FULL)
    assert rows["horizon 17, 2 frames"]["paper"] is None and rows["horizon 9, all frames"]["seeds"] == [0]
    assert "17 > 9 > 5 > 2" in t["paper"]["claims"] and "not in the paper's source" in PAPER["frames"]["claims"]


def test_the_command_writes_markdown_and_json_and_an_empty_directory_is_a_one_line_error(gating, tmp_path, capsys):
    out = tmp_path / "table"
    assert main([str(d) for d in gating] + ["--out", str(out)]) == 0
    md = (out / "ablation.md").read_text()
    assert md.startswith("# Ablation `gating`") and capsys.readouterr().out.startswith("# Ablation")
    saved = json.loads((out / "ablation.json").read_text())
    assert saved["table"] == "gating" and len(saved["rows"]) == 6 and saved["missing"]
    assert main([str(gating[0]), "--table", "lambda", "--json"]) == 0  # default --out: the first sweep's directory
    assert json.loads(capsys.readouterr().out)["table"] == "lambda" and (gating[0] / "ablation.json").exists()
    (tmp_path / "empty").mkdir()
    assert main([str(tmp_path / "empty")]) == 2
    assert "hydra.sweep.dir" in capsys.readouterr().err


@pytest.mark.parametrize(
    "table, variants, default_label",
    [
        ("gating", [{"ablation": "b"}, {"ablation": "c"}], "(d) full JVPM (gated)"),
        ("lambda", [{"recon_weight": 0.5}, {"recon_weight": 1.5}], "lambda = 1"),
        ("recon_frame", [{"recon_frame": "last"}], "first-frame target"),
        ("encoding", [{"encoding": "per_frame"}], "3D VAE over the clip"),
        ("frames", [{"frames": 2}, {"horizon": 9}], "horizon 17, all frames"),
    ],
)
def test_the_base_sweep_at_the_pipelines_defaults_gives_every_tables_default_row(
    tmp_path, table, variants, default_label
):
    # the launchers' base is the pipeline at its defaults: both students and the references, shared by every table
    base, var = tmp_path / "ablate_base", tmp_path / table
    for seed in (0, 1):
        rows = {
            "demonstrator": two(9, 10),
            "reference": two(1, 8),
            "wo_jvpm": two(0, 3 + seed),
            "jvpm": two(2, 5 + seed),
        }
        trial(base, seed, rows, seed=seed)
    for i, knobs in enumerate(variants):
        trial(var, i, {"jvpm": two(0, 1)}, seed=0, baseline=False, references=False, **knobs)
    t = build_table(load_trials([base, var]), table)
    rows = {r["label"]: r for r in t["rows"]}
    default = rows[default_label]
    assert default["seeds"] == [0, 1] and default["overall"]["successes"] == 2 + 5 + 2 + 6
    assert default["paper"] == list(FULL)
    (a,) = [r for label_, r in rows.items() if "(a)" in label_]
    assert a["overall"]["successes"] == 3 + 4 and a["seeds"] == [0, 1]
    assert "reference CNN" in rows and "demonstrator (ceiling)" in rows
    assert len([r for r in t["rows"] if r["seeds"]]) == 2 + len(variants) + 1  # (a), default, variants, reference
    assert not t["warnings"]


def test_trials_that_all_share_a_non_default_setting_are_the_tables_rows_not_extra_ones(tmp_path):
    # the long recipe runs every trial at recon_weight=0.5: its gating table's (d) row is the lambda-0.5 student, with
    # the paper's (d) beside it and a warning that says so, not a missing lambda-1 row plus an extra one
    base, var = tmp_path / "base", tmp_path / "gating"
    trial(
        base, 0, {"wo_jvpm": two(1, 5), "reference": two(2, 9), "demonstrator": two(10, 10)}, seed=0, recon_weight=0.5
    )
    trial(var, 0, {"jvpm": two(3, 8)}, seed=0, recon_weight=0.5, ablation="d", baseline=False, references=False)
    trial(var, 1, {"jvpm": two(2, 7)}, seed=0, recon_weight=0.5, ablation="b", baseline=False, references=False)
    t = build_table(load_trials([base, var]), "gating")
    rows = {r["label"]: r for r in t["rows"]}
    d = rows["(d) full JVPM (gated) [recon_weight=0.5]"]
    assert d["overall"]["successes"] == 11 and d["paper"] == list(FULL) and d["vs_a"] is not None
    assert rows["(a) no future guidance (wo/ JVPM)"]["overall"]["successes"] == 6  # (a) never sees lambda
    assert rows["(b) motor tokens only [recon_weight=0.5]"]["overall"]["successes"] == 9
    missing = [m["variant"] for m in t["missing"]]
    assert missing == ["(c) split + reconstruction, no gate [recon_weight=0.5]"]  # only what was never trained
    assert any("recon_weight=0.5" in w and "paper's default" in w for w in t["warnings"])
    assert [r["label"] for r in t["paper"]["rows"]][
        -1
    ] == "(d) full JVPM (gated)"  # the paper's block as the paper has it
    # a knob the trials disagree on is not shared: each row keeps its own label, the table's expected rows stay
    trial(var, 2, {"jvpm": two(1, 1)}, seed=1, recon_weight=1.0, ablation="d", baseline=False, references=False)
    t = build_table(load_trials([base, var]), "gating")
    assert not any("paper's default" in w for w in t["warnings"])
    assert {"(d) full JVPM (gated)", "(d) full JVPM (gated) [recon_weight=0.5]"} <= {r["label"] for r in t["rows"]}
