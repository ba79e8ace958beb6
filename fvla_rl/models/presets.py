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
from dataclasses import asdict, dataclass, replace

import torch

from fvla_rl.models.gating import GatedEncoderConfig, TokenLayout
from fvla_rl.models.heads import HeadConfig, build_action_head, head_config
from fvla_rl.models.jvpm import JVPMConfig, JVPModel
from fvla_rl.models.layers import count_parameters
from fvla_rl.models.reconstruction import ReconstructionConfig
from fvla_rl.models.student import AdapterConfig, BackboneConfig, StudentConfig, StudentVLA
from fvla_rl.models.tokenizer import TokenizerConfig, wan_vae_config

TOKEN_DIM = 48  # Wan2.2's z_dim, shared by the compact VAE


@dataclass
class ModelPreset:
    """Every component config of one scale. ``resolution`` and ``tokenizer.clip_frames`` fix the token layout."""

    name: str
    resolution: int
    tokenizer: TokenizerConfig
    jvpm: JVPMConfig
    student: StudentConfig

    @property
    def layout(self) -> TokenLayout:
        return TokenLayout.from_clip(self.tokenizer.clip_frames, self.resolution, self.tokenizer.num_views)

    def with_head(self, kind: str) -> "ModelPreset":
        """The same preset with action heads of ``kind`` ("oft" / "flow") in the pretrain model and the student."""
        return replace(self, jvpm=replace(self.jvpm, head=_head(kind, self.jvpm.head)),
                       student=replace(self.student, head=_head(kind, self.student.head, student=True)))


def _head(kind: str, like: HeadConfig, student: bool = False) -> HeadConfig:
    """A head of ``kind`` with the sizes (width, heads, horizon, action/proprio dims) of ``like``."""
    shared = {k: v for k, v in asdict(like).items() if k in ("width", "heads", "horizon", "action_dim", "proprio_dim")}
    if kind == "oft":
        shared["reads"] = "queries" if student else "pool"
    return head_config(kind, **shared)


def _make(name, resolution, frames, width, heads, mlp, head_width, flow_depth, tokenizer, backbone, adapter_width, adapter_layers, adapter_queries, horizon=16, action_dim=7):
    head = head_config("flow", width=head_width, depth=flow_depth, heads=heads, horizon=horizon, action_dim=action_dim)
    jvpm = JVPMConfig(encoder=GatedEncoderConfig(width=width, heads=heads, mlp_ratio=mlp),
                      decoder=ReconstructionConfig(heads=heads, mlp_ratio=mlp), head=head)
    student = StudentConfig(backbone=backbone, head=head,
                            adapter=AdapterConfig(width=adapter_width, out_dim=width, num_queries=adapter_queries, layers=adapter_layers, heads=heads))
    return ModelPreset(name, resolution, tokenizer, jvpm, student)


def get_preset(name: str, head: str = "flow") -> ModelPreset:
    if name == "cpu":
        pre = _make(
            "cpu", resolution=64, frames=17, width=64, heads=4, mlp=2.0, head_width=64, flow_depth=2,
            tokenizer=TokenizerConfig(preset="compact", clip_frames=17),
            # patch 8: each 64x64 view reaches the language model as 16 tokens (4 with patch 16, too coarse to place a
            # 4-pixel cube); a 64-wide vision tower (docs/results.md "Levers")
            backbone=BackboneConfig(preset="tiny", image_size=64, align_layer=1, tiny_hidden_size=64, tiny_layers=2,
                                    tiny_patch_size=8, tiny_vision_hidden=64),
            adapter_width=64, adapter_layers=1, adapter_queries=80,
        )
    elif name == "paper":
        pre = _make(
            "paper", resolution=224, frames=17, width=1024, heads=16, mlp=4.0, head_width=1024, flow_depth=8,  # widths: ours
            tokenizer=TokenizerConfig(preset="wan2.2", clip_frames=17),
            backbone=BackboneConfig(preset="qwen3-vl-4b", image_size=224, align_layer=18, dtype="bfloat16"),  # F_r layer: ours
            adapter_width=1024, adapter_layers=2, adapter_queries=980,  # adapter: ours
        )
    else:
        raise ValueError(f"model preset must be 'cpu' or 'paper', got {name!r}")
    if head == "flow":
        return pre
    pre = pre.with_head(head)
    if name == "cpu" and head == "oft":  # the tiny student's OFT queries read the image tokens through a readout
        pre = replace(pre, student=replace(pre.student, backbone=replace(pre.student.backbone, image_readout=True)))
    return pre


def build_jvpm(preset: ModelPreset, device=None, layout: TokenLayout | None = None) -> JVPModel:
    """The pretrain model; ``layout`` (the store's resolution and clip length) overrides the preset's."""
    return JVPModel(preset.jvpm, layout or preset.layout, TOKEN_DIM, device=device)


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
    jvpm = build_jvpm(preset, device)
    width = preset.jvpm.encoder.width
    oft, flow = preset.with_head("oft"), preset
    student = build_student(preset, device=device)
    student_oft = build_student(oft, device="meta")
    return {
        "tokenizer (VAE, frozen)": count_parameters(vae),
        "  of which encoder+quant_conv": count_parameters(vae.encoder) + count_parameters(vae.quant_conv),
        "gated encoder (JVPM)": count_parameters(jvpm.encoder),
        "reconstruction decoder": count_parameters(jvpm.decoder),
        "OFT head (on M_f)": _meta_count(lambda: build_action_head(oft.jvpm.head, width)),
        "flow head (on M_f)": _meta_count(lambda: build_action_head(flow.jvpm.head, width)),
        "student VLM backbone": count_parameters(student.backbone.vlm),
        "  of which vision tower": count_parameters(student.backbone.vlm.model.visual),
        "student adapter (on F_r)": count_parameters(student.adapter),
        "student flow head (on the last layer)": count_parameters(student.head),
        "student OFT head (on action queries) + its queries": count_parameters(student_oft.head) + count_parameters(student_oft.backbone) - count_parameters(student_oft.backbone.vlm),
    }


def _meta_count(fn) -> int:
    with torch.device("meta"):
        return count_parameters(fn())


def format_table(name: str, counts: dict[str, int]) -> str:
    preset = get_preset(name)
    lay = preset.layout
    lines = [
        f"preset {name}: {preset.resolution}x{preset.resolution} x {preset.tokenizer.clip_frames} frames, "
        f"tokens N={lay.num_tokens} (visual/motor {lay.num_tokens // 2}+{lay.num_tokens // 2}), target N_t={lay.num_target_tokens}",
        "| component | parameters |",
        "|---|---:|",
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
