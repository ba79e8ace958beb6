"""The compact VAE fit's levers: learning-rate schedule and object-weighted loss."""

import pytest
import torch

from fvla_rl.models.tokenizer import lr_factor, object_weights


def test_cosine_schedule_warms_up_then_decays_to_five_percent():
    f = lr_factor("cosine", steps=100, warmup_steps=10)
    assert f(0) == pytest.approx(0.1) and f(9) == pytest.approx(1.0)
    assert f(10) == pytest.approx(1.0) and f(55) == pytest.approx(0.525)
    assert f(100) == pytest.approx(0.05) and f(500) == pytest.approx(0.05)
    assert lr_factor("constant", 100)(73) == 1.0
    with pytest.raises(ValueError, match="constant' or 'cosine"):
        lr_factor("linear", 100)


def test_object_weights_mark_what_differs_from_the_batch_background():
    b, v, t, r = 4, 2, 5, 16
    video = torch.full((b, v, 3, t, r, r), -0.5)
    video[1, 0, :, 2, 5:8, 5:8] = 0.9  # an object in clip 1, view 0, frame 2
    w = object_weights(video.reshape(b * v, 3, t, r, r), b, weight=4.0)
    assert w.shape == (b * v, 1, t, r, r)
    w = w.reshape(b, v, t, r, r)
    assert torch.all(w[1, 0, 2, 4:9, 4:9] == 5.0)  # the object, dilated by one pixel
    assert w[1, 0, 2].sum() == r * r + 4.0 * 25
    assert torch.all(w[0] == 1.0) and torch.all(w[:, 1] == 1.0)  # background everywhere else
