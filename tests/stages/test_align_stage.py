"""The `align` stage through its real entry point, chained on a real `pretrain` model directory: the teacher
is frozen, beta decays, beta = 0 is the wo/ JVPM baseline with everything else identical, and the student's
model directory acts in env units through FutureVLAPolicy."""

import json

import pytest
import torch

from fvla_rl import keys
from fvla_rl.models.policy import FutureVLAPolicy
from fvla_rl.stages.align import AlignConfig, align
from fvla_rl.stages.pretrain import pretrain
from tests.stages.test_pretrain_stage import cfg as pretrain_cfg
from tests.stages.test_pretrain_stage import lerobot_store, store  # noqa: F401  (the fixtures)


@pytest.fixture(scope="module")
def teacher(store, tmp_path_factory):  # noqa: F811
    return pretrain(pretrain_cfg(store, tmp_path_factory.mktemp("runs"), steps=6)).model_dir


def cfg(store, teacher, run_root, **kw):
    base = dict(store=str(store), teacher=str(teacher), run_root=str(run_root), horizon=5, steps=6, batch_size=2, warmup_steps=1,
                val_every=3, val_batches=1, checkpoint_every=3, log_every=1, logger="none", progress=False, threads=1)
    return AlignConfig(**{**base, **kw})


def rows(run_dir):
    return [json.loads(l) for l in (run_dir / "metrics.jsonl").read_text().splitlines()]


def test_align_trains_the_student_against_a_frozen_teacher_with_a_decaying_beta(store, teacher, tmp_path, monkeypatch):  # noqa: F811
    from fvla_rl.models import teacher as teacher_mod

    seen = []
    real = teacher_mod.Teacher.forward

    def spy(self, clip_tokens):
        seen.append((self.encoder.training, torch.is_grad_enabled(), any(p.requires_grad for p in self.parameters())))
        return real(self, clip_tokens)

    monkeypatch.setattr(teacher_mod.Teacher, "forward", spy)
    res = align(cfg(store, teacher, tmp_path))
    assert seen and all(s == (False, False, False) for s in seen)  # eval mode, no grad, frozen weights
    r = rows(res.run_dir)
    betas = [x["train/beta"] for x in r]
    assert betas[0] == pytest.approx(1.0) and 0 < betas[-1] < 0.1 and betas == sorted(betas, reverse=True)
    assert all(x["train/align_mse"] > 0 for x in r) and "val/loss_action" in r[-1]  # every step aligned
    policy = FutureVLAPolicy.from_pretrained(res.model_dir, execute_steps=4)
    td = __import__("tests.models.conftest", fromlist=["student_batch"]).student_batch().select(keys.PIXELS, keys.INSTRUCTION)
    assert policy(td)["vla_action", "chunk"].shape == (2, 4, 7)


def test_beta_zero_is_the_baseline_with_the_same_data_and_no_teacher(store, teacher, tmp_path, monkeypatch):  # noqa: F811
    from fvla_rl.models import teacher as teacher_mod

    monkeypatch.setattr(teacher_mod.Teacher, "from_pretrained", classmethod(lambda *a, **k: pytest.fail("no teacher at beta = 0")))
    res = align(cfg(store, tmp_path / "no_such_teacher", tmp_path, align_weight=0.0))
    r = rows(res.run_dir)
    assert all(x["train/loss_align"] == 0 and x["train/beta"] == 0 for x in r)
    split = json.loads((res.run_dir / "split.json").read_text())
    assert split["train_episodes"]


def test_a_teacher_of_another_width_is_refused_with_what_to_do(store, teacher, tmp_path):  # noqa: F811
    with pytest.raises(ValueError, match="same model preset"):
        align(cfg(store, teacher, tmp_path, model="paper"))


def test_align_on_two_stores_saves_a_policy_that_acts_with_each_tasks_own_store_statistics(store, lerobot_store, tmp_path):  # noqa: F811
    from fvla_rl.data.store import EpisodeStore
    from tests.stages.test_pretrain_stage import mixed

    stores = [{"path": str(store), "weight": 0.7}, {"path": str(lerobot_store), "weight": 0.3}]
    teacher_dir = pretrain(mixed(store, lerobot_store, tmp_path / "pre", steps=4)).model_dir
    res = align(cfg(store, teacher_dir, tmp_path, stores=stores))
    r = rows(res.run_dir)
    assert all(x["train/mix_store"] + x["train/mix_lerobot"] == pytest.approx(1.0) for x in r) and r[-1]["train/align_mse"] > 0
    td = __import__("tests.models.conftest", fromlist=["student_batch"]).student_batch().select(keys.PIXELS, keys.INSTRUCTION)
    lerobot_task = EpisodeStore.open(lerobot_store).meta.tasks[0]
    a = FutureVLAPolicy.from_pretrained(res.model_dir, task="PickCube-v1", generator=torch.Generator().manual_seed(0))
    b = FutureVLAPolicy.from_pretrained(res.model_dir, task=lerobot_task, generator=torch.Generator().manual_seed(0))
    assert a.normalizer is a.normalizers.normalizers[0] and b.normalizer is b.normalizers.normalizers[1]
    # the same student and noise give one normalised chunk, in two stores' units (ManiSkill-like actions count
    # 1..14, LeRobot's lie in [-1, 1])
    chunk_a, chunk_b = a(td.clone())["vla_action", "chunk"], b(td.clone())["vla_action", "chunk"]
    torch.testing.assert_close(a.normalizer.normalize_actions(chunk_a), b.normalizer.normalize_actions(chunk_b), atol=1e-4, rtol=1e-4)
    assert (chunk_a - chunk_b).abs().mean() > 1
