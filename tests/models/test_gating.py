import pytest
import torch

from fvla_rl.models.gating import GatedEncoderConfig, JointVisuomotorEncoder, TokenLayout
from tests.models.conftest import LAYOUT


def tiny_encoder(ablation="full", **kw):
    torch.manual_seed(0)
    cfg = GatedEncoderConfig(
        width=16, heads=2, mlp_ratio=2.0, encoder_layers=1, visual_layers=1, motor_iterations=3, ablation=ablation, **kw
    )
    return JointVisuomotorEncoder(cfg, LAYOUT, token_dim=8)


def test_paper_layout_gives_1960_tokens_and_392_target():
    lay = TokenLayout.from_clip(17, 224)
    assert (lay.num_tokens, lay.num_target_tokens, lay.latent_frames) == (1960, 392, 5)
    assert TokenLayout.from_clip(17, 64).num_tokens == 160


def test_layout_rejects_clip_length_not_4n_plus_1():
    with pytest.raises(ValueError, match="4N\\+1"):
        TokenLayout.from_clip(16, 64)


def test_full_encoder_splits_tokens_evenly():
    v_f, m_f = tiny_encoder()(torch.randn(3, 16, 8))
    assert v_f.shape == (3, 8, 16) and m_f.shape == (3, 8, 16)


def test_the_split_puts_the_first_half_of_the_tokens_in_the_visual_stream():
    enc = tiny_encoder().eval()
    x = torch.randn(2, 16, 8)
    emb = enc.embed(x)
    v_f, m_f = enc(x)
    v_ref, m_ref = enc.streams(emb[:, :8], emb[:, 8:])
    torch.testing.assert_close(v_f, v_ref)
    torch.testing.assert_close(m_f, m_ref)


class _Constant(torch.nn.Module):
    """A stand-in cross-attention whose output is ``value`` everywhere."""

    def __init__(self, value: float):
        super().__init__()
        self.value = value

    def forward(self, queries, context):
        return torch.full_like(queries, self.value)


def _with_probes(enc, cross_value=1.0):
    """Self-attention -> identity, cross-attention -> a constant, final norm -> identity: eq. 1 then gives
    M_f = M_0 + value * sum_n sigma(r_{i(n)}) in closed form."""
    n = len(enc.motor_self)
    enc.motor_self = torch.nn.ModuleList(torch.nn.Identity() for _ in range(n))
    enc.motor_cross = torch.nn.ModuleList(_Constant(cross_value) for _ in range(n))
    enc.motor_norm = torch.nn.Identity()
    return enc


def test_gated_update_adds_sigma_r_times_the_cross_attention_each_iteration():
    enc = _with_probes(tiny_encoder().eval(), cross_value=2.0)
    with torch.no_grad():
        enc.gate_logits.copy_(torch.tensor([0.3, -1.2, 2.0]))
    m = torch.randn(2, 8, 16)
    expected = m + 2.0 * torch.sigmoid(torch.tensor([0.3, -1.2, 2.0])).sum()
    torch.testing.assert_close(enc.streams(torch.randn(2, 8, 16), m)[1], expected)


def test_shared_iterations_reuse_one_layer_one_cross_attention_and_one_r():
    enc = tiny_encoder(share_iterations=True).eval()
    assert len(enc.motor_self) == len(enc.motor_cross) == 1 and enc.gate_logits.shape == (1,)
    shared, per_iteration = (
        sum(p.numel() for p in enc.parameters()),
        sum(p.numel() for p in tiny_encoder().parameters()),
    )
    assert shared < per_iteration
    _with_probes(enc, cross_value=1.0)
    with torch.no_grad():
        enc.gate_logits.fill_(0.5)
    m = torch.randn(2, 8, 16)
    torch.testing.assert_close(enc.streams(torch.randn(2, 8, 16), m)[1], m + 3 * torch.sigmoid(torch.tensor(0.5)))


def test_closed_gate_ignores_the_visual_stream():
    enc = tiny_encoder().eval()
    with torch.no_grad():
        enc.gate_logits.fill_(-1e4)  # sigma(r) = 0: M_{n+1} = M'_n
    m = torch.randn(2, 8, 16)
    a = enc.streams(torch.randn(2, 8, 16), m)[1]
    b = enc.streams(torch.randn(2, 8, 16), m)[1]
    torch.testing.assert_close(a, b)


def test_gradient_reaches_every_gate_scalar():
    enc = tiny_encoder()
    _, m_f = enc(torch.randn(2, 16, 8))
    m_f.square().mean().backward()
    assert (enc.gate_logits.grad.abs() > 0).all()


def _visual_to_motor_grad(enc):
    v = torch.randn(2, 8, 16, requires_grad=True)
    _, m_f = enc.streams(v, torch.randn(2, 8, 16))
    (g,) = torch.autograd.grad(m_f.sum(), v, allow_unused=True)
    return torch.zeros(()) if g is None else g.abs().sum()


def test_split_no_gate_has_no_path_from_visual_to_motor_tokens():
    assert _visual_to_motor_grad(tiny_encoder("split_no_gate")) == 0


def test_full_model_has_a_path_from_visual_to_motor_tokens():
    assert _visual_to_motor_grad(tiny_encoder("full")) > 0


def test_detach_visual_kv_stops_the_action_loss_at_the_gate_but_keeps_the_forward():
    attached, detached = tiny_encoder(), tiny_encoder(detach_visual_kv=True)
    detached.load_state_dict(attached.state_dict())
    assert _visual_to_motor_grad(detached) == 0
    x = torch.randn(2, 16, 8)
    torch.testing.assert_close(attached.eval()(x)[1], detached.eval()(x)[1])


def test_motor_only_keeps_all_tokens_and_no_visual_stream():
    enc = tiny_encoder("motor_only")
    v_f, m_f = enc(torch.randn(2, 16, 8))
    assert v_f is None and m_f.shape == (2, 16, 16) and not hasattr(enc, "visual_stream")


def test_no_future_variant_is_not_an_encoder():
    with pytest.raises(ValueError, match="align_weight=0"):
        GatedEncoderConfig(ablation="no_future")


def test_config_rejects_unknown_ablation_and_indivisible_width():
    with pytest.raises(ValueError, match="ablation"):
        GatedEncoderConfig(ablation="e")
    with pytest.raises(ValueError, match="divisible"):
        GatedEncoderConfig(width=10, heads=4)


def test_encoder_rejects_clips_of_another_token_count():
    with pytest.raises(ValueError, match="expected 16 clip tokens"):
        tiny_encoder()(torch.randn(1, 20, 8))
