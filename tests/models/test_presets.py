import pytest
import torch

from fvla_rl import keys
from fvla_rl.models import graphs, presets


def test_paper_preset_has_the_papers_token_counts_on_meta():
    pre = presets.get_preset("paper")
    enc = presets.build_encoder(pre, device="meta")
    dec = presets.build_decoder(pre, device="meta")
    assert (enc.num_tokens, enc.num_joint_tokens, dec.pool.queries.shape[0]) == (1960, 980, 392)
    assert pre.student.adapter.num_queries == 980 and pre.oft.horizon == 16
    assert enc.proj.weight.is_meta


def test_cpu_preset_pretrain_step_runs_forward_and_backward():
    from fvla_rl.objectives import PretrainLoss
    from tensordict import TensorDict

    torch.manual_seed(0)
    pre = presets.get_preset("cpu")
    enc, dec, head = presets.build_encoder(pre), presets.build_decoder(pre), presets.build_head(pre)
    lay = pre.layout
    td = TensorDict({keys.CLIP_TOKENS: torch.randn(8, lay.num_tokens, 48), keys.RECON_TARGET: torch.randn(8, lay.num_target_tokens, 48),
                     keys.ACTION_CHUNK: torch.randn(8, 16, 7), keys.ACTION_MASK: torch.ones(8, 16, dtype=torch.bool)}, batch_size=[8])
    out = PretrainLoss(graphs.make_pretrain_representation(enc, dec), head)(td)
    (out["loss_action"] + out["loss_recon"]).backward()
    assert enc.gate_logits.grad is not None


def test_cpu_preset_parameter_table_lists_every_component():
    table = presets.format_table("cpu", presets.parameter_counts("cpu"))
    for name in ("tokenizer", "gated encoder", "reconstruction decoder", "OFT head", "flow head", "VLM backbone", "adapter"):
        assert name in table


@pytest.mark.slow
def test_paper_preset_parameter_counts_match_the_published_models():
    counts = presets.parameter_counts("paper")
    assert abs(counts["tokenizer (VAE, frozen)"] / 1e6 - 704.7) < 0.5  # Wan2.2-TI2V-5B VAE
    assert 4.3e9 < counts["student VLM backbone"] < 4.6e9  # Qwen3-VL-4B-Instruct
