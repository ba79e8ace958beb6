import pytest
import torch
from tensordict import TensorDict

from fvla_rl import keys
from fvla_rl.models import graphs
from fvla_rl.models.gating import JointVisuomotorEncoder
from fvla_rl.models.heads import FlowMatchingHead, OFTHead
from fvla_rl.models.reconstruction import ReconstructionDecoder
from fvla_rl.models.student import StudentVLA
from fvla_rl.models.teacher import Teacher, pool_tokens, save_encoder_checkpoint
from fvla_rl.models.gating import GatedEncoderConfig
from fvla_rl.models.tokenizer import TokenizerConfig, build_tokenizer
from tests.models.test_student import current_pixels, tiny_config

ENC = GatedEncoderConfig(token_dim=48, width=16, heads=2, mlp_ratio=2.0, encoder_layers=1, visual_layers=1, motor_iterations=2, num_views=2, latent_frames=2, spatial_tokens=4)


def parts(ablation="full"):
    torch.manual_seed(0)
    from dataclasses import asdict, replace

    enc = JointVisuomotorEncoder(**asdict(replace(ENC, ablation=ablation)))
    dec = ReconstructionDecoder(width=16, token_dim=48, num_target_tokens=8, heads=2, layers=1)
    head = OFTHead(cond_dim=16, width=16, horizon=4, action_dim=7, heads=2)
    return enc, dec, head


def batch(b=2):
    g = torch.Generator().manual_seed(0)
    return TensorDict(
        {
            keys.CLIP_PIXELS: torch.randint(0, 256, (b, 5, 2, 3, 32, 32), dtype=torch.uint8, generator=g),
            keys.CLIP_TOKENS: torch.randn(b, 16, 48, generator=g),
            keys.RECON_TARGET: torch.randn(b, 8, 48, generator=g),
            keys.ACTION_CHUNK: torch.randn(b, 4, 7, generator=g),
            keys.ACTION_MASK: torch.ones(b, 4, dtype=torch.bool),
        },
        batch_size=[b],
    )


def test_pretrain_graph_from_cached_tokens_keys():
    g = graphs.make_pretrain_graph(*parts())
    assert g.in_keys == [keys.CLIP_TOKENS]
    assert g.out_keys == [keys.VISUAL_EMBEDDING, keys.JOINT_EMBEDDING, keys.RECON, keys.ACTION_PRED]
    out = g(batch())
    assert out[keys.RECON].shape == (2, 8, 48) and out[keys.ACTION_PRED].shape == (2, 4, 7) and out[keys.JOINT_EMBEDDING].shape == (2, 8, 16)


def test_pretrain_graph_with_tokenizer_reads_pixels():
    torch.manual_seed(0)
    tok = build_tokenizer(TokenizerConfig("compact", clip_frames=5, allow_random=True, base_dim=8, decoder_base_dim=8))
    g = graphs.make_pretrain_graph(*parts(), tokenizer=tok)
    assert g.in_keys == [keys.CLIP_PIXELS]
    td = batch().exclude(keys.CLIP_TOKENS, keys.RECON_TARGET)
    out = g(td)
    assert out[keys.CLIP_TOKENS].shape == (2, 16, 48) and out[keys.RECON_TARGET].shape == (2, 8, 48)


def test_motor_only_graph_has_no_reconstruction():
    enc, _, head = parts("motor_only")
    g = graphs.make_pretrain_graph(enc, None, head)
    assert keys.RECON not in g.out_keys and g(batch())[keys.JOINT_EMBEDDING].shape == (2, 16, 16)


def test_teacher_graph_is_frozen_and_pools_to_adapter_size(tmp_path):
    enc, _, _ = parts()
    save_encoder_checkpoint(tmp_path / "jvpm.pt", ENC, enc)
    teacher = Teacher.from_checkpoint(tmp_path / "jvpm.pt", target_tokens=4)
    g = graphs.make_teacher_graph(teacher)
    assert g.in_keys == [keys.CLIP_TOKENS] and g.out_keys == [keys.TEACHER_EMBEDDING]
    td = batch()
    out = g(td)
    _, m_f = enc(td[keys.CLIP_TOKENS])
    torch.testing.assert_close(out[keys.TEACHER_EMBEDDING], pool_tokens(m_f, 4))
    assert out[keys.TEACHER_EMBEDDING].shape == (2, 4, 16) and not out[keys.TEACHER_EMBEDDING].requires_grad
    teacher.train()
    assert not teacher.encoder.training and not any(p.requires_grad for p in teacher.parameters())


def test_pool_tokens_averages_contiguous_groups():
    x = torch.arange(6.0).view(1, 6, 1)
    assert pool_tokens(x, 3).flatten().tolist() == [0.5, 2.5, 4.5]


@pytest.fixture(scope="module")
def student():
    torch.manual_seed(0)
    return StudentVLA(tiny_config("flow")).eval()


def student_batch():
    td = TensorDict({keys.PIXELS: current_pixels(), keys.ACTION_CHUNK: torch.randn(2, 4, 7), keys.ACTION_MASK: torch.ones(2, 4, dtype=torch.bool)}, batch_size=[2])
    td[keys.INSTRUCTION] = ["pick up the cube", "push it"]
    return td


def test_student_graph_keys(student):
    g = graphs.make_student_graph(student)
    assert g.in_keys == [keys.PIXELS, keys.INSTRUCTION]
    assert g.out_keys == [keys.VLM_STATES, keys.VLM_MASK, keys.ADAPTED_EMBEDDING, keys.ACTION_PRED]
    out = g(student_batch())
    assert out[keys.ADAPTED_EMBEDDING].shape == (2, 6, 16) and out[keys.ACTION_PRED].shape == (2, 4, 7)


def test_rollout_policy_needs_only_the_current_observation(student):
    policy = graphs.make_rollout_policy(student)
    assert policy.in_keys == [keys.PIXELS, keys.INSTRUCTION] and policy.out_keys == [keys.ACTION_PRED]
    td = student_batch().select(keys.PIXELS, keys.INSTRUCTION)
    out = policy(td)
    assert out[keys.ACTION_PRED].shape == (2, 4, 7) and keys.VLM_STATES not in out.keys()
