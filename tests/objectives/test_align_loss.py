import pytest
import torch
from tensordict.nn import TensorDictModule

from fvla_rl import keys
from fvla_rl.models import graphs
from fvla_rl.models.student import StudentVLA
from fvla_rl.models.teacher import Teacher
from fvla_rl.objectives import AlignLoss
from tests.models.test_graphs import batch, parts, student_batch
from tests.models.test_student import tiny_config


@pytest.fixture(scope="module")
def setup():
    torch.manual_seed(0)
    student = StudentVLA(tiny_config("oft"))
    enc, _, _ = parts()
    teacher = graphs.make_teacher_graph(Teacher(enc, target_tokens=6))
    return student, teacher


def make_loss(student, teacher, beta):
    return AlignLoss(graphs.make_backbone_module(student), TensorDictModule(student.adapter, [keys.VLM_STATES, keys.VLM_MASK], [keys.ADAPTED_EMBEDDING]), student.head, teacher, align_weight=beta)


def align_batch():
    td = student_batch()
    td[keys.CLIP_TOKENS] = batch()[keys.CLIP_TOKENS]  # the future clip, for the teacher only
    return td


def test_align_loss_is_beta_times_mse_to_the_teacher(setup):
    student, teacher = setup
    td = align_batch()
    out = make_loss(student, teacher, 0.25)(td)
    f_a = graphs.make_student_representation(student)(td.copy())[keys.ADAPTED_EMBEDDING]
    m_f = teacher(td.copy())[keys.TEACHER_EMBEDDING]
    torch.testing.assert_close(out["loss_align"], 0.25 * (f_a - m_f).pow(2).mean())
    assert out["loss_action"] > 0


def test_gradient_flows_into_student_not_teacher(setup):
    student, teacher = setup
    student.zero_grad()
    out = make_loss(student, teacher, 1.0)(align_batch())
    out["loss_align"].backward()
    assert student.adapter.out.weight.grad.abs().sum() > 0
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in student.backbone.parameters())
    assert all(p.grad is None for p in teacher.parameters())


def test_beta_zero_is_the_wo_jvpm_baseline_and_skips_the_teacher(setup):
    student, _ = setup

    class Exploding(TensorDictModule):
        def forward(self, *a, **k):
            raise AssertionError("teacher must not run when beta = 0")

    loss = make_loss(student, Exploding(torch.nn.Identity(), [keys.CLIP_TOKENS], [keys.TEACHER_EMBEDDING]), 1.0)
    loss.align_weight = 0.0
    out = loss(align_batch().exclude(keys.CLIP_TOKENS))
    assert out["loss_align"] == 0 and out["loss_action"] > 0


def test_precomputed_teacher_embedding_is_used(setup):
    student, _ = setup
    td = align_batch()
    td[keys.TEACHER_EMBEDDING] = torch.zeros(2, 6, 16)
    out = make_loss(student, None, 1.0)(td)
    f_a = graphs.make_student_representation(student)(td.copy())[keys.ADAPTED_EMBEDDING]
    torch.testing.assert_close(out["align_mse"], f_a.pow(2).mean())
