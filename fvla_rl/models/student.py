"""Student VLA of post-training (paper section 3.2, fig. 2b; appendix "Training Protocol").

    pixels [B, V, 3, R, R] uint8 (current frame only) + instruction list[str]
      -> Qwen3-VL (transformers): two images + instruction in one prompt
      -> F_r = hidden states of layer ``state_layer``   vlm_states [B, L, D_vlm], vlm_mask [B, L]
      -> Adapter (learnable queries, Transformer)       F_a = adapted_embedding [B, N_a, D]   (aligned to M_f)
      -> action head (OFT or flow) conditioned on F_r   action_pred [B, H, A]

The student never receives future frames: inference needs the current observation (and, if the
head was built with proprio_dim > 0, the proprio) only.

Image preprocessing is done in torch, without torchvision or PIL, and reproduces
``Qwen2VLImageProcessorPil`` for images already at a multiple of patch*merge (checked in the tests):
rescale to [0, 1], normalise with mean = std = 0.5, repeat the frame to the temporal patch, and
flatten patches in Qwen's (t, h/merge, w/merge, merge, merge | C, tp, p, p) order. Other sizes are
resized with bicubic interpolation to ``image_size`` (which must be a multiple of patch*merge); that
differs slightly from PIL's resampling. Each image becomes ``(image_size/patch)^2 / merge^2``
placeholder tokens between <|vision_start|> and <|vision_end|>, expanded here by hand.

Backbones: ``tiny`` is a random 2-layer config for the CPU (with a byte-level stand-in tokenizer, as
no tokenizer files ship offline); ``qwen3-vl-4b`` loads ``from_pretrained`` a local
Qwen3-VL-4B-Instruct directory (weights + tokenizer), or, with ``device="meta"``, builds the
architecture from the public config (values in :func:`qwen3_vl_4b_config`) for parameter counts.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal, Sequence

import torch
from torch import nn

from fvla_rl.models.heads import FlowHeadConfig, OFTHeadConfig, build_action_head
from fvla_rl.models.layers import CrossAttentionStack

IMAGE_MEAN = (0.5, 0.5, 0.5)
IMAGE_STD = (0.5, 0.5, 0.5)


def qwen3_vl_4b_config():
    """``Qwen3VLConfig`` of Qwen/Qwen3-VL-4B-Instruct, written from its public ``config.json``."""
    from transformers import Qwen3VLConfig

    return Qwen3VLConfig(
        text_config=dict(
            vocab_size=151936, hidden_size=2560, intermediate_size=9728, num_hidden_layers=36,
            num_attention_heads=32, num_key_value_heads=8, head_dim=128, hidden_act="silu",
            max_position_embeddings=262144, rms_norm_eps=1e-6, attention_bias=False,
            rope_parameters=dict(rope_type="default", rope_theta=5000000.0, mrope_section=[24, 20, 20], mrope_interleaved=True),
        ),
        vision_config=dict(
            depth=24, hidden_size=1024, intermediate_size=4096, num_heads=16, in_channels=3, patch_size=16,
            spatial_merge_size=2, temporal_patch_size=2, out_hidden_size=2560, num_position_embeddings=2304,
            deepstack_visual_indexes=[5, 11, 17], hidden_act="gelu_pytorch_tanh",
        ),
        image_token_id=151655, video_token_id=151656, vision_start_token_id=151652, vision_end_token_id=151653,
        tie_word_embeddings=True,
    )


def tiny_qwen3_vl_config(hidden_size: int = 64, layers: int = 2, vocab_size: int = 512, vision_hidden: int = 32, vision_depth: int = 2):
    """A random tiny ``Qwen3VLConfig`` for the CPU (special tokens at the top of the vocabulary)."""
    from transformers import Qwen3VLConfig

    head_dim = 16
    quarter = head_dim // 2
    return Qwen3VLConfig(
        text_config=dict(
            vocab_size=vocab_size, hidden_size=hidden_size, intermediate_size=2 * hidden_size, num_hidden_layers=layers,
            num_attention_heads=hidden_size // head_dim, num_key_value_heads=max(1, hidden_size // head_dim // 2), head_dim=head_dim,
            max_position_embeddings=4096,
            rope_parameters=dict(rope_type="default", rope_theta=10000.0, mrope_section=[quarter - 2 * (quarter // 4), quarter // 4, quarter // 4], mrope_interleaved=True),
        ),
        vision_config=dict(
            depth=vision_depth, hidden_size=vision_hidden, intermediate_size=2 * vision_hidden, num_heads=2, patch_size=16,
            spatial_merge_size=2, temporal_patch_size=2, out_hidden_size=hidden_size, num_position_embeddings=64,
            deepstack_visual_indexes=[0],
        ),
        image_token_id=vocab_size - 4, video_token_id=vocab_size - 3, vision_start_token_id=vocab_size - 2, vision_end_token_id=vocab_size - 1,
        tie_word_embeddings=True,
    )


class ByteTokenizer:
    """Stand-in text tokenizer for the tiny backbone: UTF-8 bytes -> ids 1..256 (0 is padding)."""

    pad_token_id = 0

    def __call__(self, text: str) -> list[int]:
        return [1 + b for b in text.encode("utf-8")]


class _HFTokenizer:
    def __init__(self, tok):
        self.tok = tok
        self.pad_token_id = tok.pad_token_id if tok.pad_token_id is not None else 0

    def __call__(self, text: str) -> list[int]:
        return self.tok(text, add_special_tokens=False)["input_ids"]


def patchify_images(images: torch.Tensor, patch_size: int = 16, merge_size: int = 2, temporal_patch_size: int = 2) -> tuple[torch.Tensor, torch.Tensor]:
    """Normalised images ``[M, 3, S, S]`` -> (``pixel_values [M * (S/p)^2, 3*tp*p*p]``, ``image_grid_thw [M, 3]``)."""
    m, c, h, w = images.shape
    gh, gw = h // patch_size, w // patch_size
    x = images.unsqueeze(1).expand(m, temporal_patch_size, c, h, w)  # a still image fills the temporal patch
    x = x.reshape(m, 1, temporal_patch_size, c, gh // merge_size, merge_size, patch_size, gw // merge_size, merge_size, patch_size)
    x = x.permute(0, 1, 4, 7, 5, 8, 3, 2, 6, 9)  # m, t, bh, bw, mh, mw, c, tp, ph, pw
    pixel_values = x.reshape(m * gh * gw, c * temporal_patch_size * patch_size * patch_size)
    grid = torch.tensor([[1, gh, gw]], dtype=torch.int64).expand(m, 3).clone()
    return pixel_values, grid


@dataclass
class BackboneConfig:
    """Config of :class:`VLMBackbone` (field names = constructor arguments)."""

    preset: Literal["tiny", "qwen3-vl-4b"] = "tiny"
    pretrained_path: str | None = None
    state_layer: int = -1  # index into hidden_states (0 = embeddings, -1 = last layer): F_r
    image_size: int = 64
    tiny_hidden_size: int = 64
    tiny_layers: int = 2
    dtype: str = "float32"
    prompt_prefix: str = "<|im_start|>user\n"
    prompt_suffix: str = "<|im_end|>\n<|im_start|>assistant\n"


class VLMBackbone(nn.Module):
    """Qwen3-VL reading the current views and the instruction:
    ``pixels [B, V, 3, R, R] uint8, instructions list[str] -> (vlm_states [B, L, D_vlm], vlm_mask [B, L] bool)``.
    """

    def __init__(
        self,
        preset: str = "tiny",
        pretrained_path: str | None = None,
        state_layer: int = -1,
        image_size: int = 64,
        tiny_hidden_size: int = 64,
        tiny_layers: int = 2,
        dtype: str = "float32",
        prompt_prefix: str = "<|im_start|>user\n",
        prompt_suffix: str = "<|im_end|>\n<|im_start|>assistant\n",
        device: str | torch.device | None = None,
    ):
        super().__init__()
        from transformers import Qwen3VLForConditionalGeneration

        torch_dtype = getattr(torch, dtype)
        if pretrained_path is not None:
            self.vlm = Qwen3VLForConditionalGeneration.from_pretrained(pretrained_path, dtype=torch_dtype)
            tok_files = [p for p in ("tokenizer.json", "tokenizer_config.json", "vocab.json") if (Path(pretrained_path) / p).exists()]
            if tok_files:
                from transformers import AutoTokenizer

                self.text_tokenizer = _HFTokenizer(AutoTokenizer.from_pretrained(pretrained_path))
            elif preset == "tiny":
                self.text_tokenizer = ByteTokenizer()
            else:
                raise FileNotFoundError(f"no tokenizer files in {pretrained_path}: download the full Qwen/Qwen3-VL-4B-Instruct repository there")
        else:
            if preset == "tiny":
                config = tiny_qwen3_vl_config(tiny_hidden_size, tiny_layers)
                self.text_tokenizer = ByteTokenizer()
            elif preset == "qwen3-vl-4b":
                if str(device) != "meta":
                    raise FileNotFoundError(
                        "the qwen3-vl-4b backbone needs pretrained_path=<local dir of Qwen/Qwen3-VL-4B-Instruct> "
                        "(`huggingface-cli download Qwen/Qwen3-VL-4B-Instruct --local-dir <dir>` on a machine with "
                        "network access); only device='meta' builds it without weights."
                    )
                config = qwen3_vl_4b_config()
                self.text_tokenizer = None
            else:
                raise ValueError(f"backbone preset must be 'tiny' or 'qwen3-vl-4b', got {preset!r}")
            with torch.device(device or "cpu"):
                self.vlm = Qwen3VLForConditionalGeneration(config).to(torch_dtype)
        cfg = self.vlm.config
        vc = cfg.vision_config
        self.patch_size, self.merge_size, self.temporal_patch_size = vc.patch_size, vc.spatial_merge_size, vc.temporal_patch_size
        if image_size % (self.patch_size * self.merge_size):
            raise ValueError(f"image_size {image_size} must be a multiple of patch*merge = {self.patch_size * self.merge_size}")
        self.image_size, self.state_layer = image_size, state_layer
        self.prompt_prefix, self.prompt_suffix = prompt_prefix, prompt_suffix
        self.hidden_size = cfg.text_config.hidden_size
        self.tokens_per_image = (image_size // self.patch_size) ** 2 // self.merge_size**2
        self.register_buffer("image_mean", torch.tensor(IMAGE_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("image_std", torch.tensor(IMAGE_STD).view(1, 3, 1, 1), persistent=False)

    def preprocess_images(self, pixels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``[B, V, 3, R, R] uint8 -> (pixel_values [B*V*P, 3*tp*p*p], image_grid_thw [B*V, 3])``."""
        imgs = pixels.reshape(-1, *pixels.shape[-3:]).float() / 255.0
        if imgs.shape[-1] != self.image_size or imgs.shape[-2] != self.image_size:
            imgs = nn.functional.interpolate(imgs, size=(self.image_size, self.image_size), mode="bicubic", align_corners=False, antialias=True).clamp(0, 1)
        imgs = (imgs - self.image_mean) / self.image_std
        return patchify_images(imgs, self.patch_size, self.merge_size, self.temporal_patch_size)

    def build_input_ids(self, instructions: Sequence[str], num_views: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Prompt ids ``[B, L]`` (right-padded) and attention mask ``[B, L]``: prefix, each view's image placeholders, instruction, suffix."""
        cfg = self.vlm.config
        tok = self.text_tokenizer
        if isinstance(tok, ByteTokenizer):
            prefix, suffix = [], []  # the tiny vocabulary has no chat-template tokens
        else:
            prefix, suffix = tok(self.prompt_prefix), tok(self.prompt_suffix)
        image = [cfg.vision_start_token_id] + [cfg.image_token_id] * self.tokens_per_image + [cfg.vision_end_token_id]
        seqs = [prefix + image * num_views + tok(text) + suffix for text in instructions]
        length = max(len(s) for s in seqs)
        ids = torch.full((len(seqs), length), tok.pad_token_id, dtype=torch.int64)
        mask = torch.zeros((len(seqs), length), dtype=torch.int64)
        for i, s in enumerate(seqs):
            ids[i, : len(s)] = torch.tensor(s)
            mask[i, : len(s)] = 1
        return ids, mask

    def forward(self, pixels: torch.Tensor, instructions) -> tuple[torch.Tensor, torch.Tensor]:
        instructions = list(instructions.tolist() if hasattr(instructions, "tolist") else instructions)
        if isinstance(instructions, str) or len(instructions) != pixels.shape[0]:
            raise ValueError(f"need one instruction per sample ({pixels.shape[0]}), got {instructions!r}")
        device = pixels.device
        pixel_values, grid = self.preprocess_images(pixels)
        ids, mask = self.build_input_ids(instructions, pixels.shape[1])
        ids, mask = ids.to(device), mask.to(device)
        out = self.vlm.model(
            input_ids=ids,
            attention_mask=mask,
            pixel_values=pixel_values.to(device, self.vlm.dtype),
            image_grid_thw=grid.to(device),
            mm_token_type_ids=(ids == self.vlm.config.image_token_id).long(),
            output_hidden_states=True,
            use_cache=False,
        )
        return out.hidden_states[self.state_layer], mask.bool()


@dataclass
class AdapterConfig:
    """Config of :class:`Adapter` (field names = constructor arguments)."""

    vlm_dim: int = 64
    width: int = 64
    out_dim: int = 64
    num_queries: int = 80
    layers: int = 2
    heads: int = 4


class Adapter(nn.Module):
    """Lightweight Transformer adapter: ``F_r [B, L, D_vlm] (+mask) -> F_a [B, N_a, D]`` with learnable queries."""

    def __init__(self, vlm_dim: int = 64, width: int = 64, out_dim: int = 64, num_queries: int = 80, layers: int = 2, heads: int = 4):
        super().__init__()
        self.in_proj = nn.Linear(vlm_dim, width)
        self.queries = nn.Parameter(torch.randn(1, num_queries, width) * 0.02)
        self.blocks = CrossAttentionStack(width, layers, heads)
        self.out = nn.Linear(width, out_dim)
        self.num_queries = num_queries

    def forward(self, vlm_states: torch.Tensor, vlm_mask: torch.Tensor | None = None) -> torch.Tensor:
        ctx = self.in_proj(vlm_states.to(self.in_proj.weight.dtype))
        q = self.queries.expand(ctx.shape[0], -1, -1)
        return self.out(self.blocks(q, ctx, vlm_mask))


@dataclass
class StudentConfig:
    """Config of :class:`StudentVLA`: backbone, adapter, and one action head (``head_kind``)."""

    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    adapter: AdapterConfig = field(default_factory=AdapterConfig)
    head_kind: Literal["oft", "flow"] = "flow"
    oft: OFTHeadConfig = field(default_factory=OFTHeadConfig)
    flow: FlowHeadConfig = field(default_factory=FlowHeadConfig)


class StudentVLA(nn.Module):
    """Container of the student's three parts; the graphs in :mod:`fvla_rl.models.graphs` wire them."""

    def __init__(self, config: StudentConfig, device: str | torch.device | None = None, backbone: VLMBackbone | None = None):
        super().__init__()
        self.config = config
        self.backbone = backbone or VLMBackbone(**asdict(config.backbone), device=device)
        with torch.device(device or "cpu"):
            self.adapter = Adapter(**asdict(config.adapter))
            self.head = build_action_head(config.head_kind, config.oft if config.head_kind == "oft" else config.flow)
        if config.adapter.vlm_dim != self.backbone.hidden_size:
            raise ValueError(f"adapter.vlm_dim {config.adapter.vlm_dim} != backbone hidden size {self.backbone.hidden_size}")
        head_cfg = config.oft if config.head_kind == "oft" else config.flow
        if head_cfg.cond_dim != self.backbone.hidden_size:
            raise ValueError(f"head cond_dim {head_cfg.cond_dim} != backbone hidden size {self.backbone.hidden_size}")

    def save_pretrained(self, directory: str | Path) -> None:
        """``<dir>/vlm`` in Hugging Face format, ``<dir>/student.pt`` (adapter, head) and ``<dir>/student.json`` (config)."""
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        self.backbone.vlm.save_pretrained(d / "vlm")
        if hasattr(self.backbone.text_tokenizer, "tok"):
            self.backbone.text_tokenizer.tok.save_pretrained(d / "vlm")
        torch.save({"adapter": self.adapter.state_dict(), "head": self.head.state_dict()}, d / "student.pt")
        (d / "student.json").write_text(json.dumps(asdict(self.config), indent=1))

    @classmethod
    def from_pretrained(cls, directory: str | Path, map_location="cpu") -> "StudentVLA":
        d = Path(directory)
        raw = json.loads((d / "student.json").read_text())
        config = StudentConfig(
            backbone=BackboneConfig(**{**raw["backbone"], "pretrained_path": str(d / "vlm")}),
            adapter=AdapterConfig(**raw["adapter"]),
            head_kind=raw["head_kind"],
            oft=OFTHeadConfig(**raw["oft"]),
            flow=FlowHeadConfig(**raw["flow"]),
        )
        student = cls(config)
        state = torch.load(d / "student.pt", map_location=map_location, weights_only=True)
        student.adapter.load_state_dict(state["adapter"])
        student.head.load_state_dict(state["head"])
        return student
