import pytest
import torch

from fvla_rl.models.gating import GatedEncoderConfig, JointVisuomotorEncoder, TokenLayout


def tiny_encoder(ablation="full", **kw):
    torch.manual_seed(0)
    return JointVisuomotorEncoder(token_dim=8, width=16, heads=2, mlp_ratio=2.0, encoder_layers=1, visual_layers=1, motor_iterations=3, num_views=2, latent_frames=2, spatial_tokens=4, ablation=ablation, **kw)


def test_paper_layout_gives_1960_tokens_and_392_target():
    lay = TokenLayout.from_clip(17, 224)
    assert (lay.num_tokens, lay.num_target_tokens, lay.latent_frames) == (1960, 392, 5)
    assert TokenLayout.from_clip(17, 64).num_tokens == 160


def test_layout_rejects_clip_length_not_4n_plus_1():
    with pytest.raises(ValueError, match="4N\\+1"):
        TokenLayout.from_clip(16, 64)


def test_full_encoder_splits_tokens_evenly():
    enc = tiny_encoder()
    v_f, m_f = enc(torch.randn(3, 16, 8))
    assert v_f.shape == (3, 8, 16) and m_f.shape == (3, 8, 16)


def test_gate_equation_matches_manual_computation():
    enc = tiny_encoder(gate_init=0.7).eval()
    with torch.no_grad():
        enc.gate_logits.copy_(torch.tensor([0.3, -1.2, 2.0]))
    v, m = torch.randn(2, 8, 16), torch.randn(2, 8, 16)
    _, m_f = enc.streams(v, m)
    v_f = enc.visual_stream(v)
    x = m
    for n in range(3):
        x_prime = enc.motor_self[n](x)
        x = torch.sigmoid(enc.gate_logits[n]) * enc.motor_cross[n](x_prime, v_f) + x_prime
    torch.testing.assert_close(m_f, enc.motor_norm(x))


def test_gradient_reaches_every_gate_scalar():
    enc = tiny_encoder()
    _, m_f = enc(torch.randn(2, 16, 8))
    m_f.square().mean().backward()
    assert enc.gate_logits.grad is not None and (enc.gate_logits.grad.abs() > 0).all()


def _visual_to_motor_grad(enc):
    v = torch.randn(2, 8, 16, requires_grad=True)
    m = torch.randn(2, 8, 16)
    _, m_f = enc.streams(v, m)
    (g,) = torch.autograd.grad(m_f.sum(), v, allow_unused=True)
    return torch.zeros(()) if g is None else g.abs().sum()


def test_split_no_gate_has_no_path_from_visual_to_motor_tokens():
    assert _visual_to_motor_grad(tiny_encoder("split_no_gate")) == 0


def test_full_model_has_a_path_from_visual_to_motor_tokens():
    assert _visual_to_motor_grad(tiny_encoder("full")) > 0


def test_motor_only_keeps_all_tokens_and_no_visual_stream():
    enc = tiny_encoder("motor_only")
    v_f, m_f = enc(torch.randn(2, 16, 8))
    assert v_f is None and m_f.shape == (2, 16, 16) and not hasattr(enc, "visual_stream")


def test_no_future_variant_is_not_an_encoder():
    with pytest.raises(ValueError, match="align_weight=0"):
        tiny_encoder("no_future")


def test_config_rejects_unknown_ablation():
    with pytest.raises(ValueError, match="ablation"):
        GatedEncoderConfig(ablation="e")
