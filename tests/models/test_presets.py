import pytest
import torch
from tensordict import TensorDict

from fvla_rl import keys
from fvla_rl.models import graphs, presets
from fvla_rl.models.heads import FlowMatchingHead, OFTHead


def test_paper_preset_has_the_papers_token_counts_on_meta():
    pre = presets.get_preset("paper")
    model = presets.build_jvpm(pre, device="meta")
    assert (model.encoder.num_tokens, model.encoder.num_joint_tokens, model.decoder.pool.queries.shape[0]) == (
        1960,
        980,
        392,
    )
    assert pre.student.adapter.num_queries == 980 and pre.jvpm.head.horizon == 16 and pre.tokenizer.clip_frames == 17
    assert model.encoder.proj.weight.is_meta


@pytest.mark.parametrize("kind, cls", [("oft", OFTHead), ("flow", FlowMatchingHead)])
def test_one_head_choice_switches_the_pretrain_and_student_heads(kind, cls):
    pre = presets.get_preset("cpu", head=kind)
    model = presets.build_jvpm(pre, device="meta")
    assert isinstance(model.head, cls) and pre.student.head.kind == kind
    if kind == "oft":
        assert (pre.jvpm.head.reads, pre.student.head.reads) == ("pool", "queries")


def test_cpu_preset_pretrain_step_runs_forward_and_backward():
    from fvla_rl.objectives import PretrainLoss

    torch.manual_seed(0)
    pre = presets.get_preset("cpu")
    model = presets.build_jvpm(pre)
    lay = pre.layout
    td = TensorDict(
        {
            keys.CLIP_TOKENS: torch.randn(8, lay.num_tokens, 48),
            keys.RECON_TARGET: torch.randn(8, lay.num_target_tokens, 48),
            keys.ACTION_CHUNK: torch.randn(8, 16, 7),
            keys.ACTION_MASK: torch.ones(8, 16, dtype=torch.bool),
        },
        batch_size=[8],
    )
    out = PretrainLoss(graphs.make_pretrain_representation(model.encoder, model.decoder), model.head)(td)
    (out["loss_action"] + out["loss_recon"]).backward()
    assert (model.encoder.gate_logits.grad.abs() > 0).all()


def test_cpu_parameter_table_counts_what_the_built_modules_hold():
    counts = presets.parameter_counts("cpu")
    pre = presets.get_preset("cpu")
    model, student = presets.build_jvpm(pre), presets.build_student(pre)
    assert counts["gated encoder (JVPM)"] == sum(p.numel() for p in model.encoder.parameters())
    assert counts["student VLM backbone"] == sum(p.numel() for p in student.backbone.vlm.parameters())
    assert counts["student flow head (on the last layer)"] == sum(p.numel() for p in student.head.parameters())
    table = presets.format_table("cpu", counts)
    assert f"{counts['reconstruction decoder'] / 1e6:,.2f} M" in table and "N=160" in table


@pytest.mark.slow
def test_paper_preset_parameter_counts_match_the_published_models():
    counts = presets.parameter_counts("paper")
    assert abs(counts["tokenizer (VAE, frozen)"] / 1e6 - 704.7) < 0.5  # Wan2.2-TI2V-5B VAE
    assert 4.3e9 < counts["student VLM backbone"] < 4.6e9  # Qwen3-VL-4B-Instruct


def test_sizes_set_on_the_command_line_reach_the_built_student_and_teacher():
    from fvla_rl.config import compose_stage
    from fvla_rl.models.student import ConvPatchStem

    sizes = ["model.head_width=128", "model.width=32", "model.backbone.patch_size=4", "model.backbone.vision_stem=conv"]
    cfg = compose_stage("align", ["head=oft", *sizes])
    pre = presets.get_preset(cfg.model, head=cfg.head)
    student = presets.build_student(pre)
    assert (
        student.head.config.width == student.head.out[1].in_features == 128
        and pre.student.adapter.out_dim == pre.jvpm.encoder.width == 32
    )
    assert student.backbone.tokens_per_image == (64 // 4) ** 2 // 4  # Qwen's 2x2 merge after patch 4
    assert isinstance(student.backbone.vlm.model.visual.patch_embed, ConvPatchStem)
    assert pre.student.backbone.image_readout  # unset: on for the tiny OFT student, as the preset
    # what the pipeline passes on gives the same node back; a default run passes nothing
    assert compose_stage("align", presets.size_overrides(cfg.model)).model == cfg.model
    assert presets.size_overrides(compose_stage("align").model) == []
    assert (
        compose_stage("pretrain", ["model=paper", "model.width=512"]).model.resolved("heads") == 16
    )  # the rest: paper's


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["model.width=30"], "multiples of model.heads"),
        (["model.heads=0"], "must be positive"),
        (["model=paper", "model.backbone.patch_size=4"], "sizes the tiny backbone"),
    ],
)
def test_sizes_that_cannot_build_are_refused_when_the_config_is_made(overrides, message):
    from fvla_rl.config import compose_stage

    with pytest.raises(ValueError, match=message):
        compose_stage("align", overrides)


def test_the_preset_name_is_checked_and_python_callers_may_give_it_as_a_string():
    assert presets.model_sizes("paper") == presets.PRESETS["paper"].filled()
    with pytest.raises(ValueError, match="cpu"):
        presets.model_sizes("large")
