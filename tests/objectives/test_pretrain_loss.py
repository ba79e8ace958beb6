import torch

from fvla_rl import keys
from fvla_rl.models import graphs
from fvla_rl.objectives import PretrainLoss
from tests.models.conftest import batch, jvpm


def parts(ablation="full", head="oft"):
    m = jvpm(ablation, head)
    return m.encoder, m.decoder, m.head


def test_pretrain_loss_returns_weighted_terms_separately():
    enc, dec, head = parts()
    loss_fn = PretrainLoss(graphs.make_pretrain_representation(enc, dec), head, recon_weight=0.5)
    td = batch()
    out = loss_fn(td)
    assert set(out.keys()) == {"loss_action", "loss_recon", "recon_mse"}
    rep = graphs.make_pretrain_representation(enc, dec)(td.copy())
    mse = (rep[keys.RECON] - rep[keys.RECON_TARGET]).pow(2).mean()
    torch.testing.assert_close(out["loss_recon"], 0.5 * mse)
    torch.testing.assert_close(
        out["loss_action"], (head(rep[keys.JOINT_EMBEDDING]) - td[keys.ACTION_CHUNK]).abs().mean()
    )
    assert set(loss_fn.in_keys) == {keys.CLIP_TOKENS, keys.RECON_TARGET, keys.ACTION_CHUNK, keys.ACTION_MASK}


def test_pretrain_loss_backward_reaches_encoder_decoder_head_and_gates():
    enc, dec, head = parts()
    out = PretrainLoss(graphs.make_pretrain_representation(enc, dec), head)(batch())
    (out["loss_action"] + out["loss_recon"]).backward()
    for m in (enc, dec, head):
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in m.parameters())
    assert enc.gate_logits.grad.abs().min() > 0


def test_recon_weight_is_schedulable():
    enc, dec, head = parts()
    loss_fn = PretrainLoss(graphs.make_pretrain_representation(enc, dec), head, recon_weight=1.0)
    loss_fn.recon_weight = 0.0
    assert loss_fn(batch())["loss_recon"] == 0


def test_padded_action_steps_do_not_affect_the_loss():
    enc, dec, head = parts()
    loss_fn = PretrainLoss(graphs.make_pretrain_representation(enc, dec), head)
    td = batch()
    td[keys.ACTION_MASK][:, 2:] = False
    a = loss_fn(td)["loss_action"]
    td[keys.ACTION_CHUNK][:, 2:] = 1e6
    torch.testing.assert_close(loss_fn(td)["loss_action"], a)


def test_flow_head_pretrain_loss_runs_with_motor_only_variant():
    enc, _, head = parts("motor_only", head="flow")
    out = PretrainLoss(graphs.make_pretrain_representation(enc, None), head)(batch())
    assert set(out.keys()) == {"loss_action"} and out["loss_action"] > 0


def test_the_action_loss_is_computed_in_normalised_units():
    from fvla_rl.models.normalizer import Normalizer

    enc, dec, head = parts()
    norm = Normalizer.from_stats("mean_std", {"mean": [1.0] * 7, "std": [4.0] * 7})
    td = batch()
    with_norm = PretrainLoss(graphs.make_pretrain_representation(enc, dec), head, normalizer=norm)(td)
    manual = td.clone()
    manual[keys.ACTION_CHUNK] = (td[keys.ACTION_CHUNK] - 1.0) / 4.0
    torch.testing.assert_close(
        with_norm["loss_action"],
        PretrainLoss(graphs.make_pretrain_representation(enc, dec), head)(manual)["loss_action"],
    )
    assert torch.equal(td[keys.ACTION_CHUNK], batch()[keys.ACTION_CHUNK])  # the caller's batch is untouched
