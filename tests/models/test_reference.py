"""The reference policy's network, its loss and its augmentation, with tensors."""

import pytest
import torch
from dataclasses import replace

from fvla_rl import keys
from fvla_rl.models.augment import random_shift
from fvla_rl.models.reference import ReferenceConfig, ReferencePolicyNet
from fvla_rl.models.student import StudentVLA
from tests.models.conftest import current_pixels, student_batch, tiny_student_config

SMALL = ReferenceConfig(channels=[8, 16], view_features=16, width=32, layers=1, horizon=4, resolution=64)


def test_the_reference_maps_two_views_and_proprio_to_a_chunk_and_learns_from_proprio():
    torch.manual_seed(0)
    net = ReferencePolicyNet(SMALL)
    pix, proprio = current_pixels(3), torch.randn(3, SMALL.proprio_dim)
    assert net(pix, proprio).shape == (3, 4, 7)
    net.loss(pix, proprio, torch.randn(3, 4, 7), torch.ones(3, 4, dtype=torch.bool)).backward()
    first = net.mlp[0].weight.grad
    assert first[:, -SMALL.proprio_dim :].abs().sum() > 0  # the gradient reaches the proprio inputs of the MLP
    with pytest.raises(ValueError, match="reads proprio"):
        net(pix)
    with pytest.raises(ValueError, match=r"pixels \[B, 2"):
        net(pix[:, :1], proprio)


def test_a_saved_reference_loads_with_the_same_outputs(tmp_path):
    net = ReferencePolicyNet(SMALL).eval()
    net.save_pretrained(tmp_path / "ref")
    back = ReferencePolicyNet.from_pretrained(tmp_path / "ref").eval()
    pix, proprio = current_pixels(2), torch.randn(2, SMALL.proprio_dim)
    torch.testing.assert_close(back(pix, proprio), net(pix, proprio))


@pytest.mark.parametrize("head", ["flow", "oft"])
def test_the_students_head_learns_from_proprio(head):
    from fvla_rl.models.policy import head_conditioning

    cfg = tiny_student_config(head)
    torch.manual_seed(0)
    student = StudentVLA(replace(cfg, head=replace(cfg.head, proprio_dim=18)))
    td = student_batch()
    cond, mask, _ = head_conditioning(student, td[keys.PIXELS], td[keys.INSTRUCTION])
    student.head.loss(cond, td[keys.ACTION_CHUNK], td[keys.ACTION_MASK], mask, torch.randn(2, 18)).backward()
    proj = student.head.cond.proprio if head == "flow" else student.head.step_proprio
    assert proj.weight.grad is not None and proj.weight.grad.abs().sum() > 0


def test_random_shift_moves_each_image_by_at_most_pad_pixels_and_keeps_uint8():
    img = torch.zeros(4, 2, 3, 16, 16, dtype=torch.uint8)
    img[..., 8, 8] = 255  # one bright pixel per image
    out = random_shift(img, 3, torch.Generator().manual_seed(0))
    assert out.dtype == torch.uint8 and out.shape == img.shape
    ys, xs = (out[:, :, 0] == 255).nonzero()[:, 2], (out[:, :, 0] == 255).nonzero()[:, 3]
    assert len(ys) == 8 and ((ys - 8).abs() <= 3).all() and ((xs - 8).abs() <= 3).all()
    assert len({(int(y), int(x)) for y, x in zip(ys, xs)}) > 1  # each image its own offset
    again = random_shift(img, 3, torch.Generator().manual_seed(0))
    assert torch.equal(out, again) and random_shift(img, 0) is img


def test_the_default_proprio_width_is_the_envs():
    from fvla_rl.envs.maniskill import PROPRIO_DIM
    from fvla_rl.models.reference import ReferenceConfig

    assert ReferenceConfig().proprio_dim == PROPRIO_DIM
