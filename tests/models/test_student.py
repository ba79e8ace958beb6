import numpy as np
import pytest
import torch

from fvla_rl.models.student import AdapterConfig, BackboneConfig, StudentConfig, StudentVLA, patchify_images
from fvla_rl.models.heads import FlowHeadConfig, OFTHeadConfig


def tiny_config(head_kind="oft"):
    return StudentConfig(
        backbone=BackboneConfig(preset="tiny", image_size=64, tiny_hidden_size=32, tiny_layers=2),
        adapter=AdapterConfig(vlm_dim=32, width=16, out_dim=16, num_queries=6, layers=1, heads=2),
        head_kind=head_kind,
        oft=OFTHeadConfig(cond_dim=32, width=16, horizon=4, action_dim=7, heads=2),
        flow=FlowHeadConfig(cond_dim=32, width=16, depth=1, heads=2, horizon=4, action_dim=7),
    )


@pytest.fixture(scope="module")
def student():
    torch.manual_seed(0)
    return StudentVLA(tiny_config()).eval()


def current_pixels(b=2, seed=0):
    return torch.randint(0, 256, (b, 2, 3, 64, 64), dtype=torch.uint8, generator=torch.Generator().manual_seed(seed))


def test_patchify_matches_qwen_image_processor_without_torchvision():
    from transformers import Qwen2VLImageProcessorPil

    proc = Qwen2VLImageProcessorPil(patch_size=16, merge_size=2, temporal_patch_size=2, min_pixels=64 * 64, max_pixels=64 * 64, image_mean=[0.5] * 3, image_std=[0.5] * 3)
    img = np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    ref = proc(images=[img], return_tensors="pt")
    x = (torch.from_numpy(img).permute(2, 0, 1)[None].float() / 255 - 0.5) / 0.5
    pv, grid = patchify_images(x)
    assert grid.tolist() == ref["image_grid_thw"].tolist()
    torch.testing.assert_close(pv, ref["pixel_values"].float(), atol=1e-5, rtol=1e-5)


def test_student_forward_uses_current_frames_and_instruction_only(student):
    states, mask = student.backbone(current_pixels(), ["pick up the cube", "push"])
    n_img = student.backbone.tokens_per_image
    assert n_img == 4 and states.shape[0] == 2 and states.shape[-1] == 32
    assert mask.sum(1).tolist() == [2 * (n_img + 2) + 16, 2 * (n_img + 2) + 4]
    f_a = student.adapter(states, mask)
    assert f_a.shape == (2, 6, 16)
    assert student.head(states, mask).shape == (2, 4, 7)


def test_padding_does_not_change_a_samples_states(student):
    alone, _ = student.backbone(current_pixels(1), ["push"])
    batched, mask = student.backbone(torch.cat([current_pixels(1), current_pixels(1, seed=1)]), ["push", "a much longer instruction"])
    torch.testing.assert_close(batched[0, : alone.shape[1]], alone[0], atol=1e-5, rtol=1e-4)


def test_images_change_the_states(student):
    a, _ = student.backbone(current_pixels(1, 0), ["push"])
    b, _ = student.backbone(current_pixels(1, 1), ["push"])
    assert (a - b).abs().max() > 1e-4


def test_state_layer_selects_intermediate_hidden_states():
    torch.manual_seed(0)
    cfg = tiny_config()
    cfg.backbone.state_layer = 1
    s1 = StudentVLA(cfg).eval()
    out = s1.backbone.vlm.model(**_inputs(s1), output_hidden_states=True)
    states, _ = s1.backbone(current_pixels(1), ["push"])
    torch.testing.assert_close(states, out.hidden_states[1])


def _inputs(student):
    pv, grid = student.backbone.preprocess_images(current_pixels(1))
    ids, mask = student.backbone.build_input_ids(["push"], 2)
    return dict(input_ids=ids, attention_mask=mask, pixel_values=pv, image_grid_thw=grid, mm_token_type_ids=(ids == student.backbone.vlm.config.image_token_id).long())


def test_student_round_trips_in_hugging_face_format(student, tmp_path):
    student.save_pretrained(tmp_path)
    assert (tmp_path / "vlm" / "config.json").exists() and (tmp_path / "vlm" / "model.safetensors").exists()
    again = StudentVLA.from_pretrained(tmp_path).eval()
    px, ins = current_pixels(), ["pick", "place"]
    a, ma = student.backbone(px, ins)
    b, mb = again.backbone(px, ins)
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    torch.testing.assert_close(student.head(a, ma), again.head(b, mb), rtol=0, atol=0)
    torch.testing.assert_close(student.adapter(a, ma), again.adapter(b, mb), rtol=0, atol=0)


def test_paper_backbone_without_weights_names_the_download():
    with pytest.raises(FileNotFoundError, match="Qwen3-VL-4B-Instruct"):
        StudentVLA(StudentConfig(backbone=BackboneConfig(preset="qwen3-vl-4b", image_size=224)))
