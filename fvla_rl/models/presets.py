"""Model presets: ``cpu`` (trains on a 2-core laptop) and ``paper`` (the paper's sizes; instantiates on
the meta device). ``python -m fvla_rl.models.presets --preset paper`` prints parameter counts per component.

Paper sizes (section 3 and appendix "Architecture Overview"): 17 frames of two 224x224 views -> 1960x48
tokens (980 visual + 980 motor), 392x48 first-frame target, 2-layer encoder, 3-layer visual stream,
3 gated motor iterations, 3-layer reconstruction decoder, chunk H = 16, Qwen3-VL-4B-Instruct backbone.
The paper does not state the transformer width, head counts, adapter/head depths or the VLM layer that
gives F_r: those values below are our choices (marked "ours").
"""

from __future__ import annotations

import argparse
from dataclasses import asdict, dataclass, field, replace
from typing import Literal

import torch

from fvla_rl.models.gating import GatedEncoderConfig, JointVisuomotorEncoder, TokenLayout
from fvla_rl.models.heads import FlowHeadConfig, OFTHeadConfig, build_action_head
from fvla_rl.models.layers import count_parameters
from fvla_rl.models.reconstruction import ReconstructionConfig, ReconstructionDecoder
from fvla_rl.models.student import AdapterConfig, BackboneConfig, StudentConfig, StudentVLA
from fvla_rl.models.tokenizer import TokenizerConfig, build_tokenizer, wan_vae_config


@dataclass
class ModelPreset:
    """Every component config of one scale. ``resolution`` and ``tokenizer.clip_frames`` fix the token layout."""

    name: str
    resolution: int
    tokenizer: TokenizerConfig
    encoder: GatedEncoderConfig
    decoder: ReconstructionConfig
    head_kind: Literal["oft", "flow"]
    oft: OFTHeadConfig
    flow: FlowHeadConfig
    student: StudentConfig
    extra: dict = field(default_factory=dict)

    @property
    def layout(self) -> TokenLayout:
        return TokenLayout.from_clip(self.tokenizer.clip_frames, self.resolution, self.tokenizer.num_views)

    @property
    def head_config(self):
        return self.oft if self.head_kind == "oft" else self.flow


def _make(name, resolution, frames, width, heads, mlp, head_kind, head_width, flow_depth, tokenizer, backbone, vlm_dim, adapter_width, adapter_layers, adapter_queries, horizon=16, action_dim=7):
    layout = TokenLayout.from_clip(frames, resolution)
    encoder = GatedEncoderConfig(token_dim=48, width=width, heads=heads, mlp_ratio=mlp, num_views=layout.views, latent_frames=layout.latent_frames, spatial_tokens=layout.spatial_tokens)
    decoder = ReconstructionConfig(width=width, token_dim=48, num_target_tokens=layout.num_target_tokens, heads=heads, mlp_ratio=mlp)
    oft = OFTHeadConfig(cond_dim=width, width=head_width, horizon=horizon, action_dim=action_dim, heads=heads)
    flow = FlowHeadConfig(cond_dim=width, width=head_width, depth=flow_depth, heads=heads, horizon=horizon, action_dim=action_dim)
    student = StudentConfig(
        backbone=backbone,
        adapter=AdapterConfig(vlm_dim=vlm_dim, width=adapter_width, out_dim=width, num_queries=adapter_queries, layers=adapter_layers, heads=heads),
        head_kind=head_kind,
        oft=replace(oft, cond_dim=vlm_dim),
        flow=replace(flow, cond_dim=vlm_dim),
    )
    return ModelPreset(name, resolution, tokenizer, encoder, decoder, head_kind, oft, flow, student)


def get_preset(name: str) -> ModelPreset:
    if name == "cpu":
        return _make(
            "cpu", resolution=64, frames=17, width=64, heads=4, mlp=2.0, head_kind="flow", head_width=64, flow_depth=2,
            tokenizer=TokenizerConfig(preset="compact", clip_frames=17),
            backbone=BackboneConfig(preset="tiny", image_size=64, state_layer=-1, tiny_hidden_size=64, tiny_layers=2),
            vlm_dim=64, adapter_width=64, adapter_layers=1, adapter_queries=80,
        )
    if name == "paper":
        return _make(
            "paper", resolution=224, frames=17, width=1024, heads=16, mlp=4.0, head_kind="flow", head_width=1024, flow_depth=8,  # widths: ours
            tokenizer=TokenizerConfig(preset="wan2.2", clip_frames=17),
            backbone=BackboneConfig(preset="qwen3-vl-4b", image_size=224, state_layer=18, dtype="bfloat16"),  # F_r layer: ours
            vlm_dim=2560, adapter_width=1024, adapter_layers=2, adapter_queries=980,  # adapter: ours
        )
    raise ValueError(f"model preset must be 'cpu' or 'paper', got {name!r}")


def build_encoder(preset: ModelPreset, device=None) -> JointVisuomotorEncoder:
    with torch.device(device or "cpu"):
        return JointVisuomotorEncoder(**asdict(preset.encoder))


def build_decoder(preset: ModelPreset, device=None) -> ReconstructionDecoder | None:
    if preset.encoder.ablation == "motor_only":
        return None
    with torch.device(device or "cpu"):
        return ReconstructionDecoder(**asdict(preset.decoder))


def build_head(preset: ModelPreset, device=None):
    with torch.device(device or "cpu"):
        return build_action_head(preset.head_kind, preset.head_config)


def build_tokenizer_from(preset: ModelPreset):
    return build_tokenizer(preset.tokenizer)


def build_student(preset: ModelPreset, device=None) -> StudentVLA:
    return StudentVLA(preset.student, device=device)


def parameter_counts(name: str) -> dict[str, int]:
    """Parameters per component (paper preset on the meta device; VAE encoder+decoder built from its config)."""
    from diffusers import AutoencoderKLWan

    preset = get_preset(name)
    device = "meta" if name == "paper" else "cpu"
    tk = preset.tokenizer
    with torch.device(device):
        vae = AutoencoderKLWan(**wan_vae_config(tk.preset, tk.base_dim, tk.decoder_base_dim, tk.num_res_blocks))
    student = build_student(preset, device=device)
    counts = {
        "tokenizer (VAE, frozen)": count_parameters(vae),
        "  of which encoder+quant_conv": count_parameters(vae.encoder) + count_parameters(vae.quant_conv),
        "gated encoder (JVPM)": count_parameters(build_encoder(preset, device)),
        "reconstruction decoder": count_parameters(build_decoder(preset, device)),
        "OFT head (on M_f)": _meta_count(lambda: build_action_head("oft", preset.oft)),
        "flow head (on M_f)": _meta_count(lambda: build_action_head("flow", preset.flow)),
        "student VLM backbone": count_parameters(student.backbone),
        "  of which vision tower": count_parameters(student.backbone.vlm.model.visual),
        "student adapter": count_parameters(student.adapter),
        f"student {preset.student.head_kind} head (on F_r)": count_parameters(student.head),
    }
    return counts


def _meta_count(fn) -> int:
    with torch.device("meta"):
        return count_parameters(fn())


def format_table(name: str, counts: dict[str, int]) -> str:
    preset = get_preset(name)
    lay = preset.layout
    lines = [
        f"preset {name}: {preset.resolution}x{preset.resolution} x {preset.tokenizer.clip_frames} frames, "
        f"tokens N={lay.num_tokens} (visual/motor {lay.num_tokens // 2}+{lay.num_tokens // 2}), target N_t={lay.num_target_tokens}",
        f"| component | parameters |",
        f"|---|---:|",
    ]
    lines += [f"| {k} | {v / 1e6:,.2f} M |" for k, v in counts.items()]
    return "\n".join(lines)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", choices=["cpu", "paper"], default="paper")
    args = parser.parse_args(argv)
    print(format_table(args.preset, parameter_counts(args.preset)))


if __name__ == "__main__":
    main()
