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
from dataclasses import asdict, dataclass, field, fields, replace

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
class BackboneSizes:
    """The student's VLM backbone (``model.backbone.*`` on the command line); ``None``: the named preset's value.

    ``hidden_size``, ``layers``, ``patch_size``, ``vision_hidden``, ``vision_depth`` and ``vision_stem`` shape the tiny
    Qwen3-VL that trains from scratch (:class:`fvla_rl.models.student.BackboneConfig`'s ``tiny_*`` fields); a
    pretrained backbone (``qwen3-vl-4b``) keeps its own and refuses them.
    """

    preset: str | None = None  # tiny | qwen3-vl-4b
    align_layer: int | None = None  # the VLM layer whose hidden states are F_r (0 = embeddings, -1 = last)
    hidden_size: int | None = None
    layers: int | None = None
    # each view reaches the language model as (image_size / patch_size)^2 / 4 tokens after Qwen's 2x2 merge
    patch_size: int | None = None
    vision_hidden: int | None = None
    vision_depth: int | None = None
    vision_stem: str | None = None  # patch | conv
    # OFT only: a linear readout of the image tokens added to every action query (docs/results.md "Levers");
    # None: on for the tiny backbone's OFT student, off otherwise
    image_readout: bool | None = None
    dtype: str | None = None  # float32 | bfloat16


TINY_SIZES = ("hidden_size", "layers", "patch_size", "vision_hidden", "vision_depth", "vision_stem")


@dataclass
class ModelSizes:
    """A model scale as a config node (``model=paper model.width=512 model.backbone.patch_size=4``): ``name`` picks the
    preset (:data:`PRESETS`) and every other field, where not ``None``, replaces that preset's value.

    The pretrain model and the student share ``width`` (M_f and the adapter's output) and ``heads``; the action heads
    (pretrain's and the student's) are ``head_width`` wide, the flow head ``flow_depth`` deep.
    """

    name: str = "cpu"  # cpu | paper
    width: int | None = None
    heads: int | None = None
    mlp_ratio: float | None = None
    head_width: int | None = None
    flow_depth: int | None = None
    adapter_width: int | None = None
    adapter_layers: int | None = None
    backbone: BackboneSizes = field(default_factory=BackboneSizes)

    def __post_init__(self):
        if isinstance(self.backbone, dict):  # from a composed (plain-container) config
            self.backbone = BackboneSizes(**self.backbone)

    def resolved(self, key: str):
        """The value of ``key`` (``backbone.<k>`` for the backbone's): this node's, else the named preset's."""
        node, base = (
            (self.backbone, PRESETS[self.name].backbone) if key.startswith("backbone.") else (self, PRESETS[self.name])
        )
        key = key.removeprefix("backbone.")
        value = getattr(node, key)
        return getattr(base, key) if value is None else value

    def filled(self) -> "ModelSizes":
        """Every ``None`` replaced by the named preset's value (what a run records); sizes checked."""
        if self.name not in PRESETS:
            raise ValueError(f"model preset must be one of {sorted(PRESETS)} (model=cpu|paper), got {self.name!r}")
        for key in ("width", "heads", "mlp_ratio", "head_width", "flow_depth", "adapter_width", "adapter_layers"):
            if self.resolved(key) <= 0:
                raise ValueError(f"model.{key} must be positive, got {self.resolved(key)}")
        if self.resolved("width") % self.resolved("heads") or self.resolved("head_width") % self.resolved("heads"):
            raise ValueError(
                f"model.width ({self.resolved('width')}) and model.head_width ({self.resolved('head_width')}) "
                f"must be multiples of model.heads ({self.resolved('heads')})"
            )
        b, preset = self.backbone, PRESETS[self.name].backbone
        given = [k for k in TINY_SIZES if getattr(b, k) is not None and getattr(b, k) != getattr(preset, k)]
        if self.resolved("backbone.preset") != "tiny" and given:
            raise ValueError(
                f"model.backbone.{given[0]} sizes the tiny backbone; the pretrained "
                f"{self.resolved('backbone.preset')} keeps its own (drop it, or set model.backbone.preset=tiny)"
            )
        top = {f.name: self.resolved(f.name) for f in fields(self) if f.name not in ("name", "backbone")}
        back = {f.name: self.resolved(f"backbone.{f.name}") for f in fields(BackboneSizes)}
        return ModelSizes(self.name, **top, backbone=BackboneSizes(**back))


def model_sizes(value: "str | dict | ModelSizes") -> ModelSizes:
    """A stage's ``model`` field as a filled :class:`ModelSizes`: a preset name (Python callers), the composed config's
    node (a dict) or a node."""
    if isinstance(value, str):
        value = ModelSizes(value)
    elif isinstance(value, dict):
        value = ModelSizes(**value)
    return value.filled()


def size_overrides(sizes: "ModelSizes | str | dict") -> list[str]:
    """The ``model.<key>=<value>`` overrides that give ``sizes`` on top of ``model=<its name>`` (the pipeline passes
    them on to pretrain and align): one per value that differs from the preset's."""
    s = model_sizes(sizes)
    base = PRESETS[s.name].filled()
    keys = [f.name for f in fields(s) if f.name not in ("name", "backbone")] + [
        f"backbone.{f.name}" for f in fields(BackboneSizes)
    ]
    out = []
    for key in keys:
        value = s.resolved(key)
        if value != base.resolved(key):
            out.append(f"model.{key}={str(value).lower() if isinstance(value, bool) else value}")
    return out


# The two scales. The paper does not state the transformer width, head counts, adapter/head depths or the VLM layer
# that gives F_r: those paper values are ours.
PRESETS = {
    "cpu": ModelSizes(
        "cpu",
        width=64,
        heads=4,
        mlp_ratio=2.0,
        head_width=64,
        flow_depth=2,
        adapter_width=64,
        adapter_layers=1,
        # patch 8: each 64x64 view reaches the language model as 16 tokens (4 with patch 16, too coarse to place a
        # 4-pixel cube); a 64-wide vision tower (docs/results.md "Levers")
        backbone=BackboneSizes(
            "tiny",
            align_layer=1,
            hidden_size=64,
            layers=2,
            patch_size=8,
            vision_hidden=64,
            vision_depth=2,
            vision_stem="patch",
            dtype="float32",
        ),
    ),
    "paper": ModelSizes(
        "paper",
        width=1024,
        heads=16,
        mlp_ratio=4.0,
        head_width=1024,
        flow_depth=8,
        adapter_width=1024,
        adapter_layers=2,
        backbone=BackboneSizes("qwen3-vl-4b", align_layer=18, dtype="bfloat16"),
    ),
}
# what a scale is beyond its sizes: the views' resolution, the tokenizer, the adapter's query count (F_a has one token
# per motor token of M_f: 80 for 17 frames of two 64x64 views, 980 at the paper's 224x224)
_SCALE = {"cpu": (64, "compact", 80), "paper": (224, "wan2.2", 980)}
CHUNK, ACTION_DIM = 16, 7  # the action chunk H and the env's action dims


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
        return replace(
            self,
            jvpm=replace(self.jvpm, head=_head(kind, self.jvpm.head)),
            student=replace(self.student, head=_head(kind, self.student.head, student=True)),
        )


def _head(kind: str, like: HeadConfig, student: bool = False) -> HeadConfig:
    """A head of ``kind`` with the sizes (width, heads, horizon, action/proprio dims) of ``like``."""
    shared = {k: v for k, v in asdict(like).items() if k in ("width", "heads", "horizon", "action_dim", "proprio_dim")}
    if kind == "oft":
        shared["reads"] = "queries" if student else "pool"
    return head_config(kind, **shared)


def get_preset(sizes: "ModelSizes | str", head: str = "flow") -> ModelPreset:
    """The component configs of ``sizes`` (a preset name, cpu | paper, or a :class:`ModelSizes`) with action heads of
    ``head``."""
    s = model_sizes(sizes)
    b = s.backbone
    resolution, tokenizer, queries = _SCALE[s.name]
    tiny = b.preset == "tiny"
    readout = (tiny and head == "oft") if b.image_readout is None else b.image_readout
    backbone = BackboneConfig(
        preset=b.preset,
        image_size=resolution,
        align_layer=b.align_layer,
        dtype=b.dtype,
        image_readout=readout,
        **{f"tiny_{k}": getattr(b, k) for k in TINY_SIZES if tiny and getattr(b, k) is not None},
    )
    flow = head_config(
        "flow", width=s.head_width, depth=s.flow_depth, heads=s.heads, horizon=CHUNK, action_dim=ACTION_DIM
    )
    jvpm = JVPMConfig(
        encoder=GatedEncoderConfig(width=s.width, heads=s.heads, mlp_ratio=s.mlp_ratio),
        decoder=ReconstructionConfig(heads=s.heads, mlp_ratio=s.mlp_ratio),
        head=flow,
    )
    student = StudentConfig(
        backbone=backbone,
        head=flow,
        adapter=AdapterConfig(
            width=s.adapter_width, out_dim=s.width, num_queries=queries, layers=s.adapter_layers, heads=s.heads
        ),
    )
    pre = ModelPreset(s.name, resolution, TokenizerConfig(preset=tokenizer, clip_frames=17), jvpm, student)
    return pre if head == "flow" else pre.with_head(head)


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
        "student OFT head (on action queries) + its queries": count_parameters(student_oft.head)
        + count_parameters(student_oft.backbone)
        - count_parameters(student_oft.backbone.vlm),
    }


def _meta_count(fn) -> int:
    with torch.device("meta"):
        return count_parameters(fn())


def format_table(name: str, counts: dict[str, int]) -> str:
    preset = get_preset(name)
    lay = preset.layout
    lines = [
        f"preset {name}: {preset.resolution}x{preset.resolution} x {preset.tokenizer.clip_frames} frames, "
        f"tokens N={lay.num_tokens} (visual/motor {lay.num_tokens // 2}+{lay.num_tokens // 2}), "
        f"target N_t={lay.num_target_tokens}",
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
