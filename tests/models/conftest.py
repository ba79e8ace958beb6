"""Shared tiny models and batches of the model and objective tests.

Model tests run single-threaded: on the shared 2-core machines intra-op threads contend with other
work and make small CPU kernels 10-50x slower (measured; see docs/benchmarks.md "Models")."""

import pytest
import torch
from tensordict import TensorDict

from fvla_rl import keys
from fvla_rl.models.gating import GatedEncoderConfig, TokenLayout
from fvla_rl.models.heads import head_config
from fvla_rl.models.jvpm import JVPMConfig, JVPModel
from fvla_rl.models.reconstruction import ReconstructionConfig
from fvla_rl.models.student import AdapterConfig, BackboneConfig, StudentConfig, StudentVLA

torch.set_num_threads(1)

# 2 views x 2 latent frames x 2x2 spatial = 16 tokens of width 48; first-frame target 8 tokens
LAYOUT = TokenLayout(views=2, latent_frames=2, spatial_h=2, spatial_w=2)
ENC = GatedEncoderConfig(width=16, heads=2, mlp_ratio=2.0, encoder_layers=1, visual_layers=1, motor_iterations=2)


def jvpm(ablation="full", head="oft", **enc) -> JVPModel:
    torch.manual_seed(0)
    cfg = JVPMConfig(
        encoder=GatedEncoderConfig(**{**ENC.__dict__, "ablation": ablation, **enc}),
        decoder=ReconstructionConfig(heads=2, layers=1),
        head=head_config(head, width=16, heads=2, horizon=4, action_dim=7, **({"depth": 1} if head == "flow" else {})),
    )
    return JVPModel(cfg, LAYOUT, 48)


def batch(b=2) -> TensorDict:
    g = torch.Generator().manual_seed(0)
    return TensorDict(
        {
            keys.CLIP_PIXELS: torch.randint(0, 256, (b, 5, 2, 3, 32, 32), dtype=torch.uint8, generator=g),
            keys.CLIP_TOKENS: torch.randn(b, 16, 48, generator=g),
            keys.RECON_TARGET: torch.randn(b, 8, 48, generator=g),
            keys.ACTION_CHUNK: torch.randn(b, 4, 7, generator=g),
            keys.ACTION_MASK: torch.ones(b, 4, dtype=torch.bool),
        },
        batch_size=[b],
    )


def tiny_student_config(head="oft", layers=2, align_layer=1, **backbone) -> StudentConfig:
    extra = {"depth": 1} if head == "flow" else {"reads": "queries"}
    return StudentConfig(
        backbone=BackboneConfig(
            preset="tiny", image_size=64, tiny_hidden_size=32, tiny_layers=layers, align_layer=align_layer, **backbone
        ),
        adapter=AdapterConfig(width=16, out_dim=16, num_queries=6, layers=1, heads=2),
        head=head_config(head, width=16, heads=2, horizon=4, action_dim=7, **extra),
    )


def tiny_student(head="oft", **kw) -> StudentVLA:
    torch.manual_seed(0)
    return StudentVLA(tiny_student_config(head, **kw))


def current_pixels(b=2, seed=0) -> torch.Tensor:
    return torch.randint(0, 256, (b, 2, 3, 64, 64), dtype=torch.uint8, generator=torch.Generator().manual_seed(seed))


def student_batch(b=2) -> TensorDict:
    td = TensorDict(
        {
            keys.PIXELS: current_pixels(b),
            keys.ACTION_CHUNK: torch.randn(b, 4, 7, generator=torch.Generator().manual_seed(1)),
            keys.ACTION_MASK: torch.ones(b, 4, dtype=torch.bool),
        },
        batch_size=[b],
    )
    td[keys.INSTRUCTION] = ["pick up the cube", "push it"][:b] + ["lift"] * max(0, b - 2)
    return td


@pytest.fixture(scope="module")
def oft_student():
    return tiny_student("oft").eval()


@pytest.fixture(scope="module")
def flow_student():
    return tiny_student("flow").eval()
