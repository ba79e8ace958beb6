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
