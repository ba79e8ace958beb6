import numpy as np
import pytest
import torch

from fvla_rl.models.student import BackboneConfig, StudentConfig, StudentVLA, patchify_images
from tests.models.conftest import current_pixels, tiny_student, tiny_student_config


def test_patchify_matches_qwen_image_processor_without_torchvision():
    from transformers import Qwen2VLImageProcessorPil

    proc = Qwen2VLImageProcessorPil(
        patch_size=16,
        merge_size=2,
        temporal_patch_size=2,
        min_pixels=64 * 64,
        max_pixels=64 * 64,
        image_mean=[0.5] * 3,
        image_std=[0.5] * 3,
    )
    img = np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    ref = proc(images=[img], return_tensors="pt")
    x = (torch.from_numpy(img).permute(2, 0, 1)[None].float() / 255 - 0.5) / 0.5
    pv, grid = patchify_images(x)
    assert grid.tolist() == ref["image_grid_thw"].tolist()
    torch.testing.assert_close(pv, ref["pixel_values"].float(), atol=1e-5, rtol=1e-5)


def test_oft_student_reads_action_queries_and_flow_student_reads_the_last_layer(oft_student, flow_student):
    n_img = oft_student.backbone.tokens_per_image
    states, mask, last, queries = oft_student.backbone(current_pixels(), ["pick up the cube", "push"])
    assert n_img == 4 and states.shape[-1] == 32 and queries.shape == (2, 4, 32)
    # the mask covers the prompt only (images with their start/end tokens, instruction), not the queries
    assert mask.sum(1).tolist() == [2 * (n_img + 2) + 16, 2 * (n_img + 2) + 4]
    assert oft_student.adapter(states, mask).shape == (2, 6, 16)
    assert oft_student.head(queries).shape == (2, 4, 7)
    out = flow_student.backbone(current_pixels(), ["pick", "push"])
    assert len(out) == 3 and flow_student.head(out[2], out[1]).shape == (2, 4, 7)


def test_action_queries_do_not_change_the_prompt_states(oft_student, flow_student):
    # same VLM weights, with and without queries: the causal mask keeps F_r at the prompt positions unchanged
    flow_student.backbone.vlm.load_state_dict(oft_student.backbone.vlm.state_dict())
    a, ma, *_ = oft_student.backbone(current_pixels(1), ["push"])
    b, mb, _ = flow_student.backbone(current_pixels(1), ["push"])
    n = int(mb.sum())
    torch.testing.assert_close(a[0, :n], b[0, :n], atol=1e-5, rtol=1e-4)


def test_padding_does_not_change_a_samples_states(flow_student):
    alone, *_ = flow_student.backbone(current_pixels(1), ["push"])
    batched, *_ = flow_student.backbone(
        torch.cat([current_pixels(1), current_pixels(1, seed=1)]), ["push", "a much longer instruction"]
    )
    torch.testing.assert_close(batched[0, : alone.shape[1]], alone[0], atol=1e-5, rtol=1e-4)


def test_images_change_the_states(flow_student):
    a, *_ = flow_student.backbone(current_pixels(1, 0), ["push"])
    b, *_ = flow_student.backbone(current_pixels(1, 1), ["push"])
    assert (a - b).abs().max() > 1e-4


@pytest.mark.parametrize("head", ["oft", "flow"])
def test_every_backbone_layer_gets_a_gradient_from_the_action_loss(head):
    from fvla_rl.objectives import AlignLoss
    from tests.models.conftest import student_batch

    student = tiny_student(head, layers=4, align_layer=2)
    loss = AlignLoss.from_student(student, align_weight=0.0)(student_batch())
    loss["loss_action"].backward()
    layers = student.backbone.vlm.model.language_model.layers
    assert len(layers) == 4
    for i, layer in enumerate(layers):
        grad = sum(p.grad.abs().sum() for p in layer.parameters() if p.grad is not None)
        assert grad > 0, f"decoder layer {i} got no gradient from L_A"


def test_align_layer_selects_the_hidden_states_the_adapter_reads():
    student = tiny_student("flow", layers=3, align_layer=1).eval()
    bb = student.backbone
    pv, grid = bb.preprocess_images(current_pixels(1))
    ids, mask, _ = bb.build_input_ids(["push"], 2)
    ref = bb.vlm.model(
        input_ids=ids,
        attention_mask=mask,
        pixel_values=pv,
        image_grid_thw=grid,
        mm_token_type_ids=(ids == bb.vlm.config.image_token_id).long(),
        output_hidden_states=True,
    )
    states, _, last = bb(current_pixels(1), ["push"])
    torch.testing.assert_close(states, ref.hidden_states[1])
    torch.testing.assert_close(last, ref.last_hidden_state)
    assert (states - last).abs().max() > 1e-3


def test_truncated_backbone_drops_the_layers_past_num_layers():
    full = tiny_student("flow", layers=4, align_layer=1).eval()
    cut = tiny_student("flow", layers=4, align_layer=1, num_layers=2).eval()
    assert len(cut.backbone.vlm.model.language_model.layers) == 2
    assert sum(p.numel() for p in cut.parameters()) < sum(p.numel() for p in full.parameters())
    with pytest.raises(ValueError, match="align_layer 3"):
        tiny_student("flow", layers=4, align_layer=3, num_layers=2)


def test_student_round_trips_in_the_project_model_format(oft_student, tmp_path):
    oft_student.save_pretrained(tmp_path)
    assert (tmp_path / "config.json").exists() and len(list(tmp_path.glob("model-*.safetensors"))) == 1
    again = StudentVLA.from_pretrained(tmp_path).eval()
    px, ins = current_pixels(), ["pick", "place"]
    for x, y in zip(oft_student.backbone(px, ins), again.backbone(px, ins)):
        torch.testing.assert_close(x, y, rtol=0, atol=0)
    s, m, _, q = again.backbone(px, ins)
    torch.testing.assert_close(oft_student.head(q), again.head(q), rtol=0, atol=0)
    torch.testing.assert_close(oft_student.adapter(s, m), again.adapter(s, m), rtol=0, atol=0)


def test_paper_backbone_without_weights_names_the_download():
    with pytest.raises(FileNotFoundError, match="Qwen3-VL-4B-Instruct"):
        StudentVLA(StudentConfig(backbone=BackboneConfig(preset="qwen3-vl-4b", image_size=224)))


def test_student_oft_head_must_read_action_queries():
    from dataclasses import replace

    cfg = tiny_student_config("oft")
    with pytest.raises(ValueError, match="reads='queries'"):
        StudentConfig(backbone=cfg.backbone, adapter=cfg.adapter, head=replace(cfg.head, reads="pool"))


def test_the_conv_stem_sees_the_whole_view_in_qwens_patch_order():
    """tiny_vision_stem=conv: Qwen's patch rows are reassembled into the image exactly, convolved, and the features come
    back in the patch order the rest of the tower expects; a saved student with the stem loads with it."""
    from fvla_rl.models.student import ConvPatchStem

    imgs = torch.randn(3, 3, 64, 64)
    rows, _ = patchify_images(imgs, 8, 2, 2)
    stem = ConvPatchStem(32, 8, 2, 2, grid=8)
    want = (
        stem.conv(imgs).view(3, 32, 4, 2, 4, 2).permute(0, 2, 4, 3, 5, 1).reshape(-1, 32)
    )  # image, block h/w, merge h/w
    assert torch.allclose(stem(rows), want, atol=1e-6)
    with pytest.raises(ValueError, match="power of 2"):
        ConvPatchStem(32, 6, 2, 2, grid=8)
    with pytest.raises(ValueError, match="pretrained backbone"):
        BackboneConfig(preset="qwen3-vl-4b", tiny_vision_stem="conv")


def test_a_student_with_the_conv_stem_saves_and_loads_it(tmp_path):
    from fvla_rl.models.student import ConvPatchStem

    torch.manual_seed(0)
    cfg = StudentConfig(backbone=BackboneConfig(tiny_patch_size=8, tiny_vision_stem="conv"))
    student = StudentVLA(cfg).eval()
    assert isinstance(student.backbone.vlm.model.visual.patch_embed, ConvPatchStem)
    student.save_pretrained(tmp_path / "s")
    again = StudentVLA.from_pretrained(tmp_path / "s").eval()
    px = torch.randint(0, 255, (2, 2, 3, 64, 64), dtype=torch.uint8)
    with torch.no_grad():
        assert torch.equal(student.backbone(px, ["a", "b"])[2], again.backbone(px, ["a", "b"])[2])


def test_the_image_readout_adds_every_image_token_to_the_action_queries_and_needs_them():
    """image_readout=True (OFT): the action-query states depend on each image token through a position-specific linear
    map; a flow student (no action queries) is refused."""
    from dataclasses import replace

    from fvla_rl.models import presets

    torch.manual_seed(0)
    pre = presets.get_preset("cpu", head="oft")
    assert pre.student.backbone.image_readout  # the cpu preset's OFT student reads its image tokens
    student = presets.build_student(pre).eval()
    px = torch.randint(0, 255, (1, 2, 3, 64, 64), dtype=torch.uint8)
    base = student.backbone(px, ["push"])[3]
    with torch.no_grad():
        student.backbone.image_readout.weight.zero_()
        student.backbone.image_readout.bias.zero_()
    assert not torch.allclose(student.backbone(px, ["push"])[3], base)  # the readout contributed
    flow = presets.get_preset("cpu", head="flow")
    with pytest.raises(ValueError, match="head=oft"):
        presets.build_student(
            replace(flow, student=replace(flow.student, backbone=replace(flow.student.backbone, image_readout=True)))
        )
