"""The `align` stage through its real entry point, chained on a real `pretrain` model directory: the teacher
is frozen, beta decays, beta = 0 is the wo/ JVPM baseline with everything else identical, and the student's
model directory acts in env units through FutureVLAPolicy."""

import json

import pytest
import torch

from fvla_rl import keys
from fvla_rl.envs.maniskill import PROPRIO_DIM
from fvla_rl.models.policy import FutureVLAPolicy
from fvla_rl.stages.align import AlignConfig, align
from fvla_rl.stages.pretrain import pretrain
from tests.stages.test_pretrain_stage import cfg as pretrain_cfg
from tests.stages.test_pretrain_stage import lerobot_store, store  # noqa: F401  (the fixtures)


@pytest.fixture(scope="module")
def teacher(store, tmp_path_factory):  # noqa: F811
    return pretrain(pretrain_cfg(store, tmp_path_factory.mktemp("runs"), steps=6)).model_dir


def cfg(store, teacher, run_root, **kw):
    base = dict(
        store=str(store),
        teacher=str(teacher),
        run_root=str(run_root),
        horizon=5,
        steps=6,
        batch_size=2,
        warmup_steps=1,
        val_every=3,
        val_batches=1,
        checkpoint_every=3,
        log_every=1,
        logger="none",
        progress=False,
        threads=1,
    )
    return AlignConfig(**{**base, **kw})


def rows(run_dir):
    return [json.loads(l) for l in (run_dir / "metrics.jsonl").read_text().splitlines()]


def observation(b=2):
    """An env-like observation of the stores' layout: current views, instruction, ManiSkill-wide proprio."""
    td = (
        __import__("tests.models.conftest", fromlist=["student_batch"])
        .student_batch(b)
        .select(keys.PIXELS, keys.INSTRUCTION)
    )
    td.set(keys.PROPRIO, torch.randn(b, PROPRIO_DIM, generator=torch.Generator().manual_seed(2)))
    return td


def test_align_trains_the_student_against_a_frozen_teacher_with_a_decaying_beta(store, teacher, tmp_path, monkeypatch):  # noqa: F811
    from fvla_rl.models import teacher as teacher_mod

    seen = []
    real = teacher_mod.Teacher.forward

    def spy(self, clip_tokens):
        seen.append((self.encoder.training, torch.is_grad_enabled(), any(p.requires_grad for p in self.parameters())))
        return real(self, clip_tokens)

    monkeypatch.setattr(teacher_mod.Teacher, "forward", spy)
    res = align(cfg(store, teacher, tmp_path, teacher_cache=False))  # the teacher in the loop
    assert seen and all(s == (False, False, False) for s in seen)  # eval mode, no grad, frozen weights
    r = rows(res.run_dir)
    betas = [x["train/beta"] for x in r]
    assert betas[0] == pytest.approx(1.0) and 0 < betas[-1] < 0.1 and betas == sorted(betas, reverse=True)
    assert all(x["train/align_mse"] > 0 for x in r) and "val/loss_action" in r[-1]  # every step aligned
    policy = FutureVLAPolicy.from_pretrained(res.model_dir, execute_steps=4)
    td = observation()
    assert policy.use_state and policy(td)["vla_action", "chunk"].shape == (
        2,
        4,
        7,
    )  # the head reads proprio (on by default)
    with pytest.raises(KeyError, match="proprio"):
        policy(td.exclude(keys.PROPRIO))


def test_beta_zero_is_the_baseline_with_the_same_data_and_no_teacher(store, teacher, tmp_path, monkeypatch):  # noqa: F811
    from fvla_rl.models import teacher as teacher_mod

    monkeypatch.setattr(
        teacher_mod.Teacher, "from_pretrained", classmethod(lambda *a, **k: pytest.fail("no teacher at beta = 0"))
    )
    res = align(cfg(store, tmp_path / "no_such_teacher", tmp_path, align_weight=0.0))
    r = rows(res.run_dir)
    assert all(x["train/loss_align"] == 0 and x["train/beta"] == 0 for x in r)
    split = json.loads((res.run_dir / "split.json").read_text())
    assert split["train_episodes"]


def test_a_teacher_of_another_width_is_refused_with_what_to_do(store, teacher, tmp_path):  # noqa: F811
    with pytest.raises(ValueError, match="same model preset"):
        align(cfg(store, teacher, tmp_path, model="paper"))


def test_cached_teacher_embeddings_give_the_losses_of_the_teacher_in_the_loop_without_calling_it(
    store, teacher, tmp_path, monkeypatch
):  # noqa: F811
    from fvla_rl.models import teacher as teacher_mod

    loop = rows(align(cfg(store, teacher, tmp_path / "loop", teacher_cache=False)).run_dir)
    calls = []
    real = teacher_mod.Teacher.forward
    monkeypatch.setattr(teacher_mod.Teacher, "forward", lambda self, t: calls.append(1) or real(self, t))
    built = rows(
        align(cfg(store, teacher, tmp_path / "build", teacher_cache=True, teacher_cache_dtype="float32")).run_dir
    )
    assert calls and (store / "teacher_cache").is_dir()  # the build ran the teacher
    calls.clear()
    cached = rows(
        align(cfg(store, teacher, tmp_path / "cached", teacher_cache=True, teacher_cache_dtype="float32")).run_dir
    )
    assert not calls  # reused: the teacher never ran
    terms = ("train/loss_align", "train/loss_action", "train/align_mse", "val/loss_align", "val/loss_action")
    for a, b, c in zip(loop, built, cached):
        for k in (t for t in terms if t in a):
            assert b[k] == pytest.approx(a[k], rel=1e-5, abs=1e-7) and c[k] == pytest.approx(
                a[k], rel=1e-5, abs=1e-7
            ), (a["step"], k)
    half = rows(align(cfg(store, teacher, tmp_path / "half", teacher_cache=True)).run_dir)  # float16 M_f
    for a, h in zip(loop, half):  # 2^-11 relative error on M_f; the 6 steps keep the runs within 1%
        for k in (t for t in terms if t in a):
            assert h[k] == pytest.approx(a[k], rel=1e-2, abs=1e-5), (a["step"], k)


def test_the_teacher_cache_is_ignored_with_pixels_and_by_the_baseline(store, teacher, tmp_path, capsys):  # noqa: F811
    def caches():
        return sorted((store / "teacher_cache").glob("*")) if (store / "teacher_cache").exists() else []

    before = caches()
    align(cfg(store, teacher, tmp_path / "pixels", tokens="pixels", steps=2, teacher_cache=True))
    assert "teacher_cache=true is ignored with tokens=pixels" in capsys.readouterr().out
    base = rows(
        align(cfg(store, tmp_path / "no_such_teacher", tmp_path / "base", align_weight=0.0, teacher_cache=True)).run_dir
    )
    assert all(x["train/loss_align"] == 0 for x in base)
    assert caches() == before  # neither built one


def eval_rows(run_dir):
    return [x for x in rows(run_dir) if "eval/success_rate" in x]


def test_eval_seeds_the_training_store_holds_are_refused_before_training(store, tmp_path):  # noqa: F811
    with pytest.raises(ValueError, match=r"overlap the training store's \(\{'PickCube-v1': \[3, 4\]\}\).*eval_seed="):
        align(cfg(store, tmp_path / "no_teacher", tmp_path, eval_every=2, eval_seed=3, eval_episodes=4))
    assert not (tmp_path / "align").exists()  # refused before the run directory or any worker


def test_eval_seeds_in_evaluates_test_range_are_refused():
    with pytest.raises(ValueError, match="overlaps evaluate's test seeds.*eval_seed >= 200000"):
        AlignConfig(eval_every=10, eval_seed=99_998, eval_episodes=5)
    AlignConfig(eval_seed=100_000)  # evaluation off: the unused seed is not checked


def test_eval_every_renders_as_the_store_records_and_refuses_a_gpu_rendered_store_without_cuda(
    tmp_path, make_episode, monkeypatch
):
    import fvla_rl.envs.maniskill as ms
    from fvla_rl.collectors.evaluation import RenderMismatchError
    from fvla_rl.data.store import EpisodeStore, StoreMeta
    from fvla_rl.runs.distributed import Ranks
    from fvla_rl.stages.policy_training import PeriodicEvaluation

    def store_rendered(name, render):
        s = EpisodeStore.create(
            tmp_path / name, StoreMeta(resolution=32, control_mode="pd_ee_delta_pose", max_frames=50)
        )
        s.meta.render = render
        s.append_episode(make_episode(5, resolution=32), task="PushCube-v1", seed=0)
        s.close()
        return EpisodeStore.open(tmp_path / name)

    cpu = {"lite_wrist_camera": False, "render_backend": "sapien_cpu"}
    evaluation = PeriodicEvaluation(AlignConfig(eval_every=2, eval_workers=0), store_rendered("cpu", cpu), Ranks())
    assert evaluation.evaluator.render == cpu  # what its workers are built with (no worker has started)
    assert {k: evaluation.evaluator._pool_args[1][k] for k in cpu} == cpu and evaluation.evaluator._pool is None

    monkeypatch.setattr(ms, "software_rendering", lambda: True)  # this machine: no CUDA
    gpu = store_rendered("gpu", {"lite_wrist_camera": False, "render_backend": "sapien_cuda"})
    with pytest.raises(RenderMismatchError, match="sapien_cuda.*sapien_cpu.*eval_allow_render_mismatch=true"):
        PeriodicEvaluation(AlignConfig(eval_every=2, eval_workers=0), gpu, Ranks())
    allowed = PeriodicEvaluation(
        AlignConfig(eval_every=2, eval_workers=0, eval_allow_render_mismatch=True), gpu, Ranks()
    )
    assert allowed.evaluator.render == cpu


EVAL = dict(eval_every=3, eval_episodes=1, eval_workers=0, eval_execute_steps=4, eval_max_steps=8, steps=7)


@pytest.mark.slow  # closed-loop episodes on the simulator (in this process)
def test_eval_every_logs_success_at_its_steps_keeps_the_best_and_resumes_exactly(store, teacher, tmp_path, monkeypatch):  # noqa: F811
    from fvla_rl.models.checkpoint import read_config
    from fvla_rl.objectives import align as align_obj
    from fvla_rl.stages.evaluate import EvaluateConfig, evaluate

    straight = align(cfg(store, teacher, tmp_path / "a", **EVAL))
    evals = eval_rows(straight.run_dir)
    assert [x["step"] for x in evals] == [3, 6, 7]  # every eval_every steps and at the last step
    for x in evals:
        assert 0 <= x["eval/success_rate"] <= 1 and x["eval/PickCube-v1/success_rate"] == x["eval/success_rate"]
        assert 0 < x["eval/mean_length"] <= 8 and x["eval/ci95_low"] <= x["eval/success_rate"] <= x["eval/ci95_high"]
    best = json.loads((straight.run_dir / "best.json").read_text())
    top = max(x["eval/success_rate"] for x in evals)
    assert best["step"] == min(
        x["step"] for x in evals if x["eval/success_rate"] == top
    )  # the max; ties keep the earlier
    assert best["success_rate"] == top and best == straight.best
    assert best["evals"] == [{"step": x["step"], "success_rate": x["eval/success_rate"]} for x in evals]
    model_best = straight.run_dir / "model_best"
    assert read_config(model_best)["weights"] == best["weights"]
    assert (read_config(model_best)["weights"] == read_config(straight.model_dir)["weights"]) == (best["step"] == 7)
    assert (straight.run_dir / "plots" / "eval.png").exists()
    # `fvla evaluate policy=<run>/model_best` on evaluate's own test seeds
    res = evaluate(
        EvaluateConfig(
            policy=str(model_best),
            store=str(store),
            episodes_per_task=1,
            execute_steps=4,
            max_steps=8,
            workers=0,
            videos_per_task=0,
            run_root=str(tmp_path / "ev"),
            progress=False,
        )
    )
    assert res["tasks"]["PickCube-v1"]["runs"][0]["seed"] == 100_000

    # a run that stops after its step-3 checkpoint resumes with the same losses and repeats the same evaluations
    real, calls = align_obj.AlignLoss.forward, {"n": 0}

    class Stop(Exception):
        pass

    def stop_at_step_4(self, td):
        calls["n"] += 1
        if calls["n"] == 5:  # steps 1-3 and the validation at step 3
            raise Stop
        return real(self, td)

    monkeypatch.setattr(align_obj.AlignLoss, "forward", stop_at_step_4)
    with pytest.raises(Stop):
        align(cfg(store, teacher, tmp_path / "b", **EVAL))
    __import__("gc").collect()  # the stopped run's directory lock goes with its frames
    monkeypatch.setattr(align_obj.AlignLoss, "forward", real)
    resumed = align(cfg(store, teacher, tmp_path / "b", **EVAL))

    def untimed(run_dir):
        return [{k: v for k, v in x.items() if not k.startswith("time/")} for x in rows(run_dir)]

    assert untimed(resumed.run_dir) == untimed(straight.run_dir)
    assert resumed.best == best  # the same step, success and weights file (named by the weights' content hash)


def test_align_on_two_stores_saves_a_policy_that_acts_with_each_tasks_own_store_statistics(
    store, lerobot_store, tmp_path
):  # noqa: F811
    from fvla_rl.data.store import EpisodeStore
    from tests.stages.test_pretrain_stage import mixed

    stores = [{"path": str(store), "weight": 0.7}, {"path": str(lerobot_store), "weight": 0.3}]
    teacher_dir = pretrain(mixed(store, lerobot_store, tmp_path / "pre", steps=4)).model_dir
    with pytest.raises(
        ValueError, match="proprio of different widths.*proprio=false"
    ):  # 21-d ManiSkill vs 8-d LeRobot proprio
        align(cfg(store, teacher_dir, tmp_path / "refused", stores=stores))
    res = align(cfg(store, teacher_dir, tmp_path, stores=stores, proprio=False))
    r = rows(res.run_dir)
    assert (
        all(x["train/mix_store"] + x["train/mix_lerobot"] == pytest.approx(1.0) for x in r)
        and r[-1]["train/align_mse"] > 0
    )
    td = observation()
    lerobot_task = EpisodeStore.open(lerobot_store).meta.tasks[0]
    a = FutureVLAPolicy.from_pretrained(res.model_dir, task="PickCube-v1", generator=torch.Generator().manual_seed(0))
    b = FutureVLAPolicy.from_pretrained(res.model_dir, task=lerobot_task, generator=torch.Generator().manual_seed(0))
    assert a.normalizer is a.normalizers.normalizers[0] and b.normalizer is b.normalizers.normalizers[1]
    # the same student and noise give one normalised chunk, in two stores' units (ManiSkill-like actions count
    # 1..14, LeRobot's lie in [-1, 1])
    chunk_a, chunk_b = a(td.clone())["vla_action", "chunk"], b(td.clone())["vla_action", "chunk"]
    torch.testing.assert_close(
        a.normalizer.normalize_actions(chunk_a), b.normalizer.normalize_actions(chunk_b), atol=1e-4, rtol=1e-4
    )
    assert (chunk_a - chunk_b).abs().mean() > 1


def test_the_state_auxiliary_loss_trains_the_queries_to_locate_the_cube_and_leaves_acting_alone(tmp_path):
    from fvla_rl.models.student import StudentVLA
    from fvla_rl.objectives import AlignLoss
    from tests.data.test_state_targets import privileged_store

    store = privileged_store(tmp_path / "store", ["PickCube-v1", "PickCube-v1", "LiftPegUpright-v1"] * 4)
    res = align(cfg(store.path, tmp_path / "no_teacher", tmp_path, align_weight=0.0, head="oft", state_aux_weight=0.5))
    r = rows(res.run_dir)
    assert all(x["train/loss_state"] > 0 for x in r) and r[-1]["val/loss_state"] > 0
    # acting never reads the state head: the saved policy loads and acts from views, instruction and proprio alone
    policy = FutureVLAPolicy.from_pretrained(res.model_dir, execute_steps=4)
    assert policy(observation())["vla_action", "chunk"].shape == (2, 4, 7)
    # the loss, by a second route: the head on the mean query state against the finite targets only
    student = StudentVLA.from_pretrained(res.model_dir)
    assert student.state_head.out_features == 3  # [cube]: its xyz
    loss = AlignLoss.from_student(student, align_weight=0.0, state_aux_weight=0.5)
    td = observation(3)
    td.set(keys.ACTION_CHUNK, torch.zeros(3, student.config.head.horizon, 7))
    td.set(keys.ACTION_MASK, torch.ones(3, student.config.head.horizon, dtype=torch.bool))
    target = torch.tensor([[0.5, -1.0, 2.0], [float("nan")] * 3, [1.0, 0.0, -0.5]])
    td.set(keys.STATE_TARGET, target)
    with torch.no_grad():
        got = loss(td)["loss_state"]
        _, _, _, queries = student.backbone(td.get(keys.PIXELS), td.get(keys.INSTRUCTION))
        pred = student.state_head(queries.mean(1))
    want = 0.5 * (pred[[0, 2]] - target[[0, 2]]).pow(2).mean()
    torch.testing.assert_close(got, want)
    with pytest.raises(ValueError, match="use head=oft"):
        cfg(store.path, tmp_path, tmp_path, head="flow", state_aux_weight=0.5)
