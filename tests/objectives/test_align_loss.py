import pytest
import torch
from tensordict.nn import TensorDictModule

from fvla_rl import keys
from fvla_rl.models import graphs
from fvla_rl.models.teacher import Teacher
from fvla_rl.objectives import AlignLoss
from tests.models.conftest import batch, jvpm, student_batch, tiny_student


@pytest.fixture(scope="module")
def setup():
    student = tiny_student("oft")
    teacher = graphs.make_teacher_graph(Teacher(jvpm().encoder, target_tokens=6))
    return student, teacher


def align_batch():
    td = student_batch()
    td[keys.CLIP_TOKENS] = batch()[keys.CLIP_TOKENS]  # the future clip, for the teacher only
    return td


def test_align_loss_is_beta_times_mse_to_the_teacher(setup):
    student, teacher = setup
    td = align_batch()
    out = AlignLoss.from_student(student, teacher, 0.25)(td)
    f_a = graphs.make_student_representation(student)(td.copy())[keys.ADAPTED_EMBEDDING]
    m_f = teacher(td.copy())[keys.TEACHER_EMBEDDING]
    torch.testing.assert_close(out["loss_align"], 0.25 * (f_a - m_f).pow(2).mean())
    assert out["loss_action"] > 0


def test_alignment_reads_the_configured_layer_and_the_head_the_last():
    student = tiny_student("flow", layers=3, align_layer=1).eval()
    td = align_batch()
    td[keys.TEACHER_EMBEDDING] = torch.zeros(2, 6, 16)
    out = AlignLoss.from_student(student, None, 1.0)(td)
    states, mask, last = student.backbone(td[keys.PIXELS], td[keys.INSTRUCTION])
    torch.testing.assert_close(out["align_mse"], student.adapter(states, mask).pow(2).mean())
    # a different align_layer changes the alignment term and leaves the action term's input alone
    student.backbone.config.align_layer = 2
    out2 = AlignLoss.from_student(student, None, 1.0)(td)
    assert (out2["align_mse"] - out["align_mse"]).abs() > 1e-6


def test_gradient_flows_into_student_not_teacher(setup):
    student, teacher = setup
    student.zero_grad()
    out = AlignLoss.from_student(student, teacher, 1.0)(align_batch())
    out["loss_align"].backward()
    assert student.adapter.out.weight.grad.abs().sum() > 0
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in student.backbone.parameters())
    assert all(p.grad is None for p in teacher.parameters())


def test_beta_zero_is_the_wo_jvpm_baseline_and_skips_the_teacher(setup):
    student, _ = setup

    class Exploding(TensorDictModule):
        def forward(self, *a, **k):
            raise AssertionError("teacher must not run when beta = 0")

    loss = AlignLoss.from_student(
        student, Exploding(torch.nn.Identity(), [keys.CLIP_TOKENS], [keys.TEACHER_EMBEDDING]), 1.0
    )
    loss.align_weight = 0.0
    out = loss(align_batch().exclude(keys.CLIP_TOKENS))
    assert out["loss_align"] == 0 and out["loss_action"] > 0


def test_precomputed_teacher_embedding_is_used(setup):
    student, _ = setup
    td = align_batch()
    td[keys.TEACHER_EMBEDDING] = torch.zeros(2, 6, 16)
    out = AlignLoss.from_student(student, None, 1.0)(td)
    f_a = graphs.make_student_representation(student)(td.copy())[keys.ADAPTED_EMBEDDING]
    torch.testing.assert_close(out["align_mse"], f_a.pow(2).mean())


def test_teacher_and_adapter_of_other_sizes_are_refused_with_what_to_set(setup):
    student, _ = setup
    td = align_batch()
    td[keys.TEACHER_EMBEDDING] = torch.zeros(2, 5, 16)
    with pytest.raises(ValueError, match="target_tokens"):
        AlignLoss.from_student(student, None, 1.0)(td)
