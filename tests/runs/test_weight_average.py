"""The moving average of the weights (``ema_decay``): the recurrence recomputed by hand, tied weights averaged
once, buffers copied, and the swap that validation and saving use leaves the trained weights in place."""

import pytest
import torch

from fvla_rl.runs.train import TrainLoopConfig, WeightAverage


class Tied(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.a = torch.nn.Linear(3, 3)
        self.b = torch.nn.Linear(3, 3)
        self.b.weight = self.a.weight  # one tensor under two names
        self.register_buffer("count", torch.zeros((), dtype=torch.long))
        self.register_buffer("stat", torch.zeros(3))


def test_the_average_follows_the_warmed_up_recurrence_with_tied_weights_once():
    torch.manual_seed(0)
    model = Tied()
    ema = WeightAverage(model, decay=0.9)
    by_hand = {k: v.detach().clone() for k, v in model.named_parameters()}
    for step in range(1, 8):
        with torch.no_grad():
            for p in model.parameters():
                p.add_(torch.randn_like(p))
            model.count += 1
            model.stat.fill_(float(step))
        ema.update(model, step)
        d = min(0.9, (1 + step) / (10 + step))
        by_hand = {k: d * by_hand[k] + (1 - d) * p.detach() for k, p in model.named_parameters()}
    for k, p in ema.module.named_parameters():
        torch.testing.assert_close(p, by_hand[k])
    assert ema.module.b.weight is ema.module.a.weight  # the copy keeps the tie
    assert int(ema.module.count) == 7 and torch.equal(ema.module.stat, torch.full((3,), 7.0))  # copied, not averaged
    assert not any(p.requires_grad for p in ema.module.parameters())


def test_the_swap_puts_the_average_in_and_the_trained_weights_back():
    model = Tied()
    ema = WeightAverage(model, decay=0.5)
    with torch.no_grad():
        model.a.weight.add_(1.0)
    own = model.a.weight.detach().clone()
    ema.update(model, 1000)  # d = 0.5: halfway
    with ema.swapped_into(model):
        torch.testing.assert_close(model.a.weight, ema.module.a.weight)
        assert not torch.equal(model.a.weight, own)
    assert torch.equal(model.a.weight, own)


@pytest.mark.parametrize("bad", [1.0, -0.1, 1.5])
def test_a_decay_outside_zero_one_is_refused_with_the_range(bad):
    with pytest.raises(ValueError, match=r"ema_decay must be in \[0, 1\)"):
        TrainLoopConfig(ema_decay=bad)
