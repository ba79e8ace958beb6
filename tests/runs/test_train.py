"""The training-loop pieces of fvla_rl/runs/train.py that the stage tests do not reach: precision choices."""

import pytest
import torch

from fvla_rl.runs.train import autocast


def test_auto_precision_is_fp32_on_the_cpu_and_bf16_there_is_refused_with_the_fix():
    with autocast("auto", torch.device("cpu")):
        assert (torch.ones(2, 2) @ torch.ones(2, 2)).dtype == torch.float32
    with pytest.raises(ValueError, match="precision=auto"):
        autocast("bf16", torch.device("cpu"))


@pytest.mark.gpu
def test_auto_precision_runs_the_forward_in_bf16_on_cuda():
    if not torch.cuda.is_available():
        pytest.skip("needs CUDA")
    x = torch.ones(4, 4, device="cuda")
    with autocast("auto", torch.device("cuda")):
        assert (x @ x).dtype == torch.bfloat16


class _Stream:
    def __init__(self):
        self.g = torch.Generator().manual_seed(0)

    def sample(self):
        from tensordict import TensorDict

        return TensorDict({"x": torch.randn(4, 3, generator=self.g)}, batch_size=[4])


class _Net(torch.nn.Linear):
    def save_pretrained(self, path):
        path.mkdir(parents=True, exist_ok=True)
        torch.save(self.state_dict(), path / "weights.pt")


class _Loss(torch.nn.Module):
    def __init__(self, net):
        super().__init__()
        self.net = net

    def forward(self, batch):
        return {"loss_mse": self.net(batch["x"]).pow(2).mean()}


class _Logger:
    def log(self, metrics, step):
        pass

    def close(self):
        pass


def test_fit_emits_a_span_for_each_phase_of_each_step(tmp_path):
    """What `fvla bench pretrain` reads (fvla_rl.spans): a phase whose span were lost would be timed as zero."""
    from fvla_rl.runs.distributed import Ranks
    from fvla_rl.runs.rundir import RunDir
    from fvla_rl.runs.train import TrainLoop, TrainLoopConfig, fit
    from fvla_rl.spans import SpanRecorder

    cfg = TrainLoopConfig(run_root=str(tmp_path), steps=4, log_every=2, val_every=4, checkpoint_every=2, progress=False)
    net = _Net(3, 1)
    loss = _Loss(net)
    opt = torch.optim.SGD(net.parameters(), lr=0.1)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda step: 1.0)
    run = RunDir(tmp_path / "test" / "default", {})
    with SpanRecorder() as rec:
        fit(
            TrainLoop(
                "test",
                cfg,
                net,
                "model",
                loss,
                loss,
                [_Stream()],
                [_Stream().sample()],
                opt,
                sched,
                {},
                run,
                0,
                _Logger(),
                Ranks(),
                torch.device("cpu"),
            )
        )
    names = [n for n, _, _ in rec.spans]
    assert (
        names.count("sampling") == names.count("train_step") == names.count("forward") == names.count("grad_clip") == 4
    )
    assert names.count("step_metrics") == names.count("log") == names.count("checkpoint") == 2
    assert names.count("validation") == 1
    # a step's forward and clipping end inside its train_step span, which ends after its batch was drawn
    assert names[:4] == ["sampling", "forward", "grad_clip", "train_step"]
