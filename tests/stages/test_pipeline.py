"""The whole chain through the real entry points on the real simulator, at the smallest scale that runs
every stage: collect (ManiSkill demos) -> tokenizer -> pretrain -> align w/ and wo/ JVPM -> evaluate both.
A rerun reuses every finished stage."""

import json
import subprocess
import sys

import pytest


def args(root):
    return [
        sys.executable,
        "-m",
        "fvla_rl.stages.pipeline",
        f"root={root}",
        "tasks=[PushCube]",
        "episodes_per_task=3",
        "workers=0",
        "resolution=32",
        "tokenizer_steps=4",
        "pretrain_steps=4",
        "align_steps=2",
        "eval_episodes=1",
        "reference_steps=3",
        "execute_steps=8",
        "logger=none",
        "progress=false",
        f"hydra.run.dir={root}/hydra",
    ]


@pytest.mark.slow
def test_pipeline_chains_every_stage_through_real_checkpoints_and_a_rerun_reuses_them(tmp_path):
    root = tmp_path / "pipe"
    first = subprocess.run(args(root), capture_output=True, text=True, timeout=1800)
    assert first.returncode == 0, first.stdout[-3000:] + first.stderr[-3000:]
    summary = json.loads((root / "summary.json").read_text())
    assert (
        set(summary["success"]) == {"demonstrator", "reference", "jvpm", "wo_jvpm"}
        and "overall" in summary["success"]["jvpm"]
    )
    assert summary["max_steps"] == {"PushCube-v1": 100}  # the imitation limit, recorded
    for path in (
        "store/meta.json",
        "pretrain/default/model/config.json",
        "align/jvpm/model/config.json",
        "align/wo_jvpm/model/config.json",
        "reference/cnn/model/config.json",
        "evaluate/demonstrator/results.json",
        "evaluate/reference/results.json",
        "evaluate/jvpm/results.json",
        "evaluate/wo_jvpm/results.json",
    ):
        assert (root / path).exists(), path
    assert (
        "closed-loop success" in first.stdout
        and "wo/ JVPM" in first.stdout
        and "demonstrator (ceiling)" in first.stdout
    )
    again = subprocess.run(args(root), capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr[-3000:]
    assert again.stdout.count("reused") == 10


def test_a_sweep_trial_pipeline_reads_a_shared_store_and_can_leave_out_the_baseline(tmp_path):
    from fvla_rl.config import compose_stage
    from fvla_rl.stages.pipeline import stage_overrides

    shared = tmp_path / "store"
    cfg = compose_stage(
        "pipeline",
        [f"root={tmp_path / 'trial_0'}", f"store={shared}", "baseline=false", "recon_weight=0.5", "experiment=lam"],
    )
    steps = stage_overrides(cfg)
    assert list(steps) == [
        "pretrain",
        "align_jvpm",
        "reference",
        "evaluate_demonstrator",
        "evaluate_reference",
        "evaluate_jvpm",
    ]
    assert f"store={shared}" in steps["pretrain"] and "recon_weight=0.5" in steps["pretrain"]
    assert all(f"store={shared}" in o for o in steps.values()) and "experiment=lam" in steps["align_jvpm"]
    assert f"run_root={tmp_path / 'trial_0'}" in steps["pretrain"]
    full = stage_overrides(compose_stage("pipeline", [f"root={tmp_path / 'p'}"]))
    assert list(full) == [
        "collect",
        "tokenizer",
        "pretrain",
        "align_jvpm",
        "align_wo_jvpm",
        "reference",
        "evaluate_demonstrator",
        "evaluate_reference",
        "evaluate_jvpm",
        "evaluate_wo_jvpm",
    ]
    lean = stage_overrides(compose_stage("pipeline", [f"root={tmp_path / 'p'}", "references=false", "baseline=false"]))
    assert list(lean) == ["collect", "tokenizer", "pretrain", "align_jvpm", "evaluate_jvpm"]
    with pytest.raises(ValueError, match="vae_path"):
        compose_stage("pipeline", ["model=paper"])


def test_a_base_trial_of_variant_a_is_extended_in_place_by_the_default_trial(tmp_path):
    # the ablation launchers' base was `ablation=a` until it became the pipeline at its defaults: every step the old
    # trial ran has the same settings in the new one, so a rerun reuses them and adds only the teacher's chain
    from fvla_rl.config import compose_stage
    from fvla_rl.stages.pipeline import stage_overrides

    given = ["store=/s", f"root={tmp_path}", "seed=1"]
    old = stage_overrides(compose_stage("pipeline", [*given, "ablation=a"]))
    new = stage_overrides(compose_stage("pipeline", given))
    assert all(new[step] == o for step, o in old.items())
    assert sorted(set(new) - set(old)) == ["align_jvpm", "evaluate_jvpm", "pretrain"]


def test_the_moving_average_reaches_every_trained_policy_and_eval_seed_every_evaluation(tmp_path):
    from fvla_rl.stages.pipeline import PipelineConfig, stage_overrides

    steps = stage_overrides(PipelineConfig(root=str(tmp_path), ema_decay=0.999, eval_seed=200000))
    trained = {k for k, o in steps.items() if "ema_decay=0.999" in o}
    assert trained == {"align_jvpm", "align_wo_jvpm", "reference"}  # the teacher trains as it did
    assert {k for k, o in steps.items() if "seed=200000" in o} == {k for k in steps if k.startswith("evaluate_")}
    assert not [
        o
        for k, v in steps.items()
        if k.startswith("evaluate_")
        for o in v
        if o.startswith("seed=") and o != "seed=200000"
    ]


# --- the ablations' variant knobs (launchers/ablate_*.sh), built from explicit arguments (no YAML, no training)


def test_default_knobs_add_no_override_so_existing_stages_json_stay_valid(tmp_path):
    from fvla_rl.stages.pipeline import PipelineConfig, stage_overrides

    steps = stage_overrides(PipelineConfig(root=str(tmp_path)))
    knobs = ("ablation=", "recon_frame=", "encoding=", "horizon=", "frames=", "model", "batch_size=", "ema_decay=")
    assert not [o for overrides in steps.values() for o in overrides if o.startswith(knobs)]
    assert list(steps) == [
        "collect",
        "tokenizer",
        "pretrain",
        "align_jvpm",
        "align_wo_jvpm",
        "reference",
        "evaluate_demonstrator",
        "evaluate_reference",
        "evaluate_jvpm",
        "evaluate_wo_jvpm",
    ]


def test_sizes_reach_pretrain_and_both_students_the_backbones_only_the_students(tmp_path):
    from fvla_rl.config import compose_stage
    from fvla_rl.stages.pipeline import stage_overrides

    steps = stage_overrides(
        compose_stage("pipeline", [f"root={tmp_path}", "model.head_width=128", "model.backbone.patch_size=2"])
    )
    sized = {name for name, overrides in steps.items() if "model.head_width=128" in overrides}
    assert sized == {"pretrain", "align_jvpm", "align_wo_jvpm"}
    patched = {name for name, overrides in steps.items() if "model.backbone.patch_size=2" in overrides}
    assert patched == {"align_jvpm", "align_wo_jvpm"}  # pretrain builds no VLM backbone
    student = compose_stage("align", steps["align_jvpm"]).model  # what the stage then runs with
    assert student.head_width == 128 and student.backbone.patch_size == 2


def test_the_main_jobs_students_see_64_tokens_per_view_and_model_paper_keeps_its_backbone(tmp_path):
    """conf/pipeline/model/cpu.yaml gives the students patch 4 (docs/results.md "The main job's students: patch 4");
    the cpu preset's other users keep its 8, and model=paper's pretrained backbone gets no tiny size."""
    from fvla_rl.config import compose_stage
    from fvla_rl.models.presets import PRESETS
    from fvla_rl.stages.pipeline import stage_overrides

    steps = stage_overrides(compose_stage("pipeline", [f"root={tmp_path}"]))
    assert compose_stage("align", steps["align_wo_jvpm"]).model.backbone.patch_size == 4
    assert not [o for o in steps["pretrain"] if o.startswith("model.")]
    assert PRESETS["cpu"].backbone.patch_size == 8 and compose_stage("align", []).model.backbone.patch_size == 8
    paper = compose_stage("pipeline", [f"root={tmp_path}", "model=paper", "vae_path=v", "vlm_path=l"])
    assert not [o for o in stage_overrides(paper)["align_jvpm"] if o.startswith("model.backbone")]


def test_the_students_batch_reaches_both_students_only(tmp_path):
    from fvla_rl.config import compose_stage
    from fvla_rl.stages.pipeline import stage_overrides

    steps = stage_overrides(compose_stage("pipeline", [f"root={tmp_path}", "align_batch_size=32"]))
    batched = {name for name, overrides in steps.items() if "batch_size=32" in overrides}
    assert batched == {"align_jvpm", "align_wo_jvpm"}  # pretrain and the reference keep their own
    assert compose_stage("align", steps["align_wo_jvpm"]).batch_size == 32


def test_gating_variant_reaches_pretrain_only_as_the_group_letter(tmp_path):
    from fvla_rl.config import compose_stage
    from fvla_rl.stages.pipeline import stage_overrides

    # from the command line, as launchers/ablate_gating.sh gives it (`ablation=c` is pretrain's group choice)
    cfg = compose_stage(
        "pipeline",
        [f"root={tmp_path}", f"store={tmp_path / 's'}", "ablation=c", "seed=2", "baseline=false", "references=false"],
    )
    assert cfg.ablation == "c"
    steps = stage_overrides(cfg)
    assert list(steps) == ["pretrain", "align_jvpm", "evaluate_jvpm"]
    assert "ablation=c" in steps["pretrain"] and "seed=2" in steps["pretrain"] and "seed=2" in steps["align_jvpm"]
    assert not any(o.startswith("ablation=") for o in steps["align_jvpm"] + steps["evaluate_jvpm"])
    # the training seed never moves the evaluation scenes: evaluate keeps its own test seeds (100000..)
    assert not any(o.startswith("seed=") for o in steps["evaluate_jvpm"])


def test_variant_a_trains_no_teacher_and_reports_the_wo_jvpm_student(tmp_path):
    from fvla_rl.stages.pipeline import PipelineConfig, make_summary, stage_overrides

    cfg = PipelineConfig(root=str(tmp_path), store=str(tmp_path / "s"), ablation="a")
    assert list(stage_overrides(cfg)) == [
        "align_wo_jvpm",
        "reference",
        "evaluate_demonstrator",
        "evaluate_reference",
        "evaluate_wo_jvpm",
    ]
    with pytest.raises(ValueError, match="variant a is the baseline"):
        PipelineConfig(ablation="a", baseline=False)
    with pytest.raises(ValueError, match="variant letter"):
        PipelineConfig(ablation="e")
    assert PipelineConfig(ablation="full").ablation == "d"  # the group's value, as conf/ablation/d.yaml writes it

    def result(s, n):
        task = {"success_rate": s / n, "successes": s, "episodes": n, "ci95": [0.0, 1.0]}
        return {"tasks": {"PushCube-v1": task}, "overall": task, "max_steps": {"PushCube-v1": 100}}

    summary = make_summary(
        cfg, {"align_wo_jvpm": {"seconds": 1.0}}, {"reference": result(3, 10), "wo_jvpm": result(2, 10)}
    )
    assert summary["student"] == "wo_jvpm" and summary["objective"] == 0.2
    assert summary["counts"]["wo_jvpm"] == {"PushCube-v1": [2, 10], "overall": [2, 10]}
    assert summary["config"]["ablation"] == "a" and summary["max_steps"] == {"PushCube-v1": 100}


def test_recon_frame_and_clip_strategy_reach_every_stage_that_builds_or_reads_clips(tmp_path):
    from fvla_rl.config import compose_stage
    from fvla_rl.stages.pipeline import PipelineConfig, stage_overrides

    steps = stage_overrides(
        compose_stage("pipeline", [f"root={tmp_path}", "recon_frame=last", "horizon=9", "frames=5"])
    )
    for step in ("tokenizer", "pretrain"):
        assert {"recon_frame=last", "horizon=9", "frames=5"} <= set(steps[step]), step
    for step in (
        "align_jvpm",
        "align_wo_jvpm",
    ):  # both students: their token count follows the clip; recon_frame is the teacher's
        assert {"horizon=9", "frames=5"} <= set(steps[step]) and "recon_frame=last" not in steps[step], step
    for step in ("collect", "reference", "evaluate_jvpm", "evaluate_demonstrator"):
        assert not any(o.startswith(("horizon=", "frames=", "recon_frame=")) for o in steps[step]), step
    with pytest.raises(ValueError, match="4N\\+1"):
        PipelineConfig(horizon=10)
    with pytest.raises(ValueError, match="Tab. 16"):
        PipelineConfig(frames=3)
    with pytest.raises(ValueError, match="recon_frame"):
        PipelineConfig(recon_frame="middle")


def test_the_encoding_reaches_the_tokenizer_cache_and_pretrain_and_align_reads_it_from_the_teacher(tmp_path):
    from fvla_rl.stages.pipeline import PipelineConfig, stage_overrides

    steps = stage_overrides(PipelineConfig(root=str(tmp_path), encoding="per_frame"))
    for step, expected in (("tokenizer", True), ("pretrain", True), ("align_jvpm", False), ("align_wo_jvpm", False)):
        assert ("encoding=per_frame" in steps[step]) is expected, step
    with pytest.raises(ValueError, match="encoding must be one of"):
        PipelineConfig(encoding="vqgan")
