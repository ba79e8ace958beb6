import pytest
import torch

from fvla_rl import keys
from fvla_rl.models import graphs
from fvla_rl.models.jvpm import JVPModel
from fvla_rl.models.teacher import Teacher, pool_tokens
from fvla_rl.models.tokenizer import TokenizerConfig, build_tokenizer
from tests.models.conftest import batch, jvpm, student_batch


def test_pretrain_graph_from_cached_tokens_keys():
    g = graphs.make_pretrain_graph(jvpm())
    assert g.in_keys == [keys.CLIP_TOKENS]
    assert g.out_keys == [keys.VISUAL_EMBEDDING, keys.JOINT_EMBEDDING, keys.RECON, keys.ACTION_PRED]
    out = g(batch())
    assert (
        out[keys.RECON].shape == (2, 8, 48)
        and out[keys.ACTION_PRED].shape == (2, 4, 7)
        and out[keys.JOINT_EMBEDDING].shape == (2, 8, 16)
    )


def test_vae_in_the_loop_graph_equals_the_cached_token_graph():
    torch.manual_seed(0)
    tok = build_tokenizer(TokenizerConfig("compact", clip_frames=5, allow_random=True, base_dim=8, decoder_base_dim=8))
    model = jvpm().eval()
    in_loop = graphs.make_pretrain_graph(model, tokenizer=tok)
    assert in_loop.in_keys == [keys.CLIP_PIXELS]
    td = batch().exclude(keys.CLIP_TOKENS, keys.RECON_TARGET)
    a = in_loop(td.copy())
    cached = td.copy().update(dict(zip((keys.CLIP_TOKENS, keys.RECON_TARGET), tok(td[keys.CLIP_PIXELS]))))
    b = graphs.make_pretrain_graph(model)(cached)
    for key in (keys.CLIP_TOKENS, keys.RECON_TARGET, keys.JOINT_EMBEDDING, keys.RECON, keys.ACTION_PRED):
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0)


def test_motor_only_graph_has_no_reconstruction():
    model = jvpm("motor_only")
    assert model.decoder is None
    g = graphs.make_pretrain_graph(model)
    assert keys.RECON not in g.out_keys and g(batch())[keys.JOINT_EMBEDDING].shape == (2, 16, 16)


def test_teacher_from_a_pretrain_model_directory_is_frozen_and_pools(tmp_path):
    model = jvpm()
    model.save_pretrained(tmp_path / "jvpm")
    teacher = Teacher.from_pretrained(tmp_path / "jvpm", target_tokens=4)
    g = graphs.make_teacher_graph(teacher)
    assert g.in_keys == [keys.CLIP_TOKENS] and g.out_keys == [keys.TEACHER_EMBEDDING]
    td = batch()
    out = g(td)
    _, m_f = model.eval().encoder(td[keys.CLIP_TOKENS])
    torch.testing.assert_close(out[keys.TEACHER_EMBEDDING], pool_tokens(m_f, 4))
    assert out[keys.TEACHER_EMBEDDING].shape == (2, 4, 16) and not out[keys.TEACHER_EMBEDDING].requires_grad
    teacher.train()
    assert not teacher.encoder.training and not any(p.requires_grad for p in teacher.parameters())


def test_jvpm_round_trip_restores_every_output(tmp_path):
    model = jvpm(head="flow").eval()
    model.save_pretrained(tmp_path)
    again = JVPModel.from_pretrained(tmp_path).eval()
    assert again.layout == model.layout and again.config == model.config
    a, b = (
        graphs.make_pretrain_representation(model.encoder, model.decoder)(batch()),
        graphs.make_pretrain_representation(again.encoder, again.decoder)(batch()),
    )
    torch.testing.assert_close(a[keys.RECON], b[keys.RECON], rtol=0, atol=0)
    noise = torch.randn(2, 4, 7)
    torch.testing.assert_close(
        model.head.sample(a[keys.JOINT_EMBEDDING], noise=noise),
        again.head.sample(b[keys.JOINT_EMBEDDING], noise=noise),
        rtol=0,
        atol=0,
    )


def test_pool_tokens_averages_contiguous_groups():
    x = torch.arange(6.0).view(1, 6, 1)
    assert pool_tokens(x, 3).flatten().tolist() == [0.5, 2.5, 4.5]


@pytest.mark.parametrize("head", ["oft", "flow"])
def test_student_graph_runs_one_vlm_pass_for_adapter_and_head(head, oft_student, flow_student):
    student = oft_student if head == "oft" else flow_student
    g = graphs.make_student_graph(student)
    assert g.in_keys == [keys.PIXELS, keys.INSTRUCTION]
    cond = keys.ACTION_QUERY_STATES if head == "oft" else keys.VLM_OUTPUT
    assert cond in g.out_keys and keys.ADAPTED_EMBEDDING in g.out_keys and g.out_keys[-1] == keys.ACTION_PRED
    calls = []
    hook = student.backbone.register_forward_hook(lambda *a: calls.append(1))
    try:
        out = g(student_batch())
    finally:
        hook.remove()
    assert len(calls) == 1
    assert out[keys.ADAPTED_EMBEDDING].shape == (2, 6, 16) and out[keys.ACTION_PRED].shape == (2, 4, 7)
    # the head's output is what the head computes from the key it reads
    if head == "oft":
        torch.testing.assert_close(out[keys.ACTION_PRED], student.head(out[cond]))


def test_rollout_policy_needs_only_the_current_observation(oft_student):
    policy = graphs.make_rollout_policy(oft_student)
    assert policy.in_keys == [keys.PIXELS, keys.INSTRUCTION] and policy.out_keys == [keys.ACTION_PRED]
    out = policy(student_batch().select(keys.PIXELS, keys.INSTRUCTION))
    assert out[keys.ACTION_PRED].shape == (2, 4, 7) and keys.VLM_STATES not in out.keys()
