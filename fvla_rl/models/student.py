"""Student VLA of post-training (paper section 3.2, fig. 2b; appendix "Training Protocol").

    pixels [B, V, 3, R, R] uint8 (current frame only) + instruction list[str]
      -> Qwen3-VL (transformers): two images + instruction in one prompt (+ H action-query tokens for OFT)
      -> one forward pass gives
           F_r  = hidden states of layer ``align_layer``     vlm_states [B, L, D_vlm], vlm_mask [B, L]
           last = last layer's (normed) hidden states         vlm_output [B, L, D_vlm]
           action-query tokens at the last layer (OFT only)   action_query_states [B, H, D_vlm]
      -> Adapter (learnable queries, Transformer) on F_r    F_a = adapted_embedding [B, N_a, D]   (aligned to M_f)
      -> action head: flow (GR00T-style) cross-attends to ``vlm_output``; OFT reads ``action_query_states``
         then the paper's two residual MLP blocks                               action_pred [B, H, A]

Why the heads read the last layer: both frameworks condition their action module on the VLM's output,
so every backbone layer is trained by L_A; reading F_r (an intermediate layer) would leave the layers
above it computed but untrained. F_r stays a configurable intermediate layer for the alignment loss only.
A truncated backbone is an explicit option (``num_layers``): it drops the layers past ``num_layers`` so
the heads read that layer and no compute is wasted.

OFT action queries (OpenVLA-OFT's parallel decoding): H learnable embeddings are placed after the prompt
(placeholder ids swapped for the embeddings by a hook on the token embedding) and read at the last layer.
Deviation: Qwen3-VL's causal mask is kept, so query h sees the prompt and queries < h (OpenVLA-OFT makes
its action tokens attend bidirectionally); the causal mask also means the queries do not change F_r at
the prompt positions. ``vlm_mask`` is True at prompt tokens only.

The student never receives future frames: inference needs the current observation (and, if the head was
built with proprio_dim > 0, the proprio) only.

Image preprocessing is done in torch, without torchvision or PIL, and reproduces
``Qwen2VLImageProcessorPil`` for images already at a multiple of patch*merge (checked in the tests):
rescale to [0, 1], normalise with the processor's mean / std (0.5 / 0.5, or the model directory's
``preprocessor_config.json``), repeat the frame to the temporal patch, and flatten patches in Qwen's
(t, h/merge, w/merge, merge, merge | C, tp, p, p) order. Other sizes are resized with bicubic
interpolation to ``image_size`` (a multiple of patch*merge); that differs slightly from PIL's resampling.

Prompts: with a real model directory the model's own tokenizer and chat template build the prompt
(``apply_chat_template``, one image entry per view, then the instruction), and each image placeholder is
expanded to ``(image_size/patch)^2 / merge^2`` tokens as Qwen's processor does. ``AutoProcessor`` itself
is not instantiated: Qwen3-VL's processor needs torchvision, which does not import beside the pinned
CPU torch (docs/stack.md). The tiny offline backbone has no tokenizer files: a byte-level stand-in and a
hand-built prompt serve it.

Backbones: ``tiny`` is a random 2-layer config for the CPU; ``qwen3-vl-4b`` loads ``from_pretrained`` a
local Qwen3-VL-4B-Instruct directory (weights + tokenizer), or, with ``device="meta"``, builds the
architecture from the public config (values in :func:`qwen3_vl_4b_config`) for parameter counts.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal, Sequence

import torch
from torch import nn

from fvla_rl import keys
from fvla_rl.models.checkpoint import load_weights, read_config, save_model
from fvla_rl.models.heads import FlowHeadConfig, HeadConfig, OFTHeadConfig, build_action_head, head_config
from fvla_rl.models.layers import CrossAttentionStack

IMAGE_MEAN = (0.5, 0.5, 0.5)
IMAGE_STD = (0.5, 0.5, 0.5)
TOKENIZER_FILES = ("tokenizer.json", "tokenizer_config.json", "vocab.json")


def qwen3_vl_4b_config():
    """``Qwen3VLConfig`` of Qwen/Qwen3-VL-4B-Instruct, written from its public ``config.json``."""
    from transformers import Qwen3VLConfig

    return Qwen3VLConfig(
        text_config=dict(
            vocab_size=151936,
            hidden_size=2560,
            intermediate_size=9728,
            num_hidden_layers=36,
            num_attention_heads=32,
            num_key_value_heads=8,
            head_dim=128,
            hidden_act="silu",
            max_position_embeddings=262144,
            rms_norm_eps=1e-6,
            attention_bias=False,
            rope_parameters=dict(
                rope_type="default", rope_theta=5000000.0, mrope_section=[24, 20, 20], mrope_interleaved=True
            ),
        ),
        vision_config=dict(
            depth=24,
            hidden_size=1024,
            intermediate_size=4096,
            num_heads=16,
            in_channels=3,
            patch_size=16,
            spatial_merge_size=2,
            temporal_patch_size=2,
            out_hidden_size=2560,
            num_position_embeddings=2304,
            deepstack_visual_indexes=[5, 11, 17],
            hidden_act="gelu_pytorch_tanh",
        ),
        image_token_id=151655,
        video_token_id=151656,
        vision_start_token_id=151652,
        vision_end_token_id=151653,
        tie_word_embeddings=True,
    )


def tiny_qwen3_vl_config(
    hidden_size: int = 64,
    layers: int = 2,
    vocab_size: int = 512,
    vision_hidden: int = 32,
    vision_depth: int = 2,
    patch_size: int = 16,
    grid: int = 8,
):
    """A random tiny ``Qwen3VLConfig`` for the CPU (special tokens at the top of the vocabulary); ``grid``: patches per
    side of the learned position-embedding table (interpolated to other sizes, as Qwen3-VL does)."""
    from transformers import Qwen3VLConfig

    head_dim = 16
    quarter = head_dim // 2
    return Qwen3VLConfig(
        text_config=dict(
            vocab_size=vocab_size,
            hidden_size=hidden_size,
            intermediate_size=2 * hidden_size,
            num_hidden_layers=layers,
            num_attention_heads=hidden_size // head_dim,
            num_key_value_heads=max(1, hidden_size // head_dim // 2),
            head_dim=head_dim,
            max_position_embeddings=4096,
            rope_parameters=dict(
                rope_type="default",
                rope_theta=10000.0,
                mrope_section=[quarter - 2 * (quarter // 4), quarter // 4, quarter // 4],
                mrope_interleaved=True,
            ),
        ),
        vision_config=dict(
            depth=vision_depth,
            hidden_size=vision_hidden,
            intermediate_size=2 * vision_hidden,
            num_heads=2,
            patch_size=patch_size,
            spatial_merge_size=2,
            temporal_patch_size=2,
            out_hidden_size=hidden_size,
            num_position_embeddings=grid * grid,
            deepstack_visual_indexes=[0],
        ),
        image_token_id=vocab_size - 4,
        video_token_id=vocab_size - 3,
        vision_start_token_id=vocab_size - 2,
        vision_end_token_id=vocab_size - 1,
        tie_word_embeddings=True,
    )


class ByteTokenizer:
    """Stand-in text tokenizer for the tiny backbone: UTF-8 bytes -> ids 1..256 (0 is padding)."""

    pad_token_id = 0

    def __call__(self, text: str) -> list[int]:
        return [1 + b for b in text.encode("utf-8")]


class _HFTokenizer:
    """The model's own tokenizer; prompts through its chat template when it has one."""

    def __init__(self, tok):
        self.tok = tok
        self.pad_token_id = tok.pad_token_id if tok.pad_token_id is not None else 0

    def __call__(self, text: str) -> list[int]:
        return self.tok(text, add_special_tokens=False)["input_ids"]

    def prompt(self, instruction: str, num_views: int, image_token: str, tokens_per_image: int) -> list[int]:
        """Chat-template prompt: one image per view, then the instruction; image placeholders expanded."""
        if getattr(self.tok, "chat_template", None):
            content = [{"type": "image"} for _ in range(num_views)] + [{"type": "text", "text": instruction}]
            text = self.tok.apply_chat_template(
                [{"role": "user", "content": content}], tokenize=False, add_generation_prompt=True
            )
            if text.count(image_token) != num_views:
                raise ValueError(
                    f"the chat template rendered {text.count(image_token)} {image_token} placeholders "
                    f"for {num_views} images"
                )
            text = text.replace(image_token, image_token * tokens_per_image)
        else:  # no template shipped: Qwen's own layout written out
            image = "<|vision_start|>" + image_token * tokens_per_image + "<|vision_end|>"
            text = f"<|im_start|>user\n{image * num_views}{instruction}<|im_end|>\n<|im_start|>assistant\n"
        return self(text)


def patchify_images(
    images: torch.Tensor, patch_size: int = 16, merge_size: int = 2, temporal_patch_size: int = 2
) -> tuple[torch.Tensor, torch.Tensor]:
    """Normalised images ``[M, 3, S, S]`` -> (``pixel_values [M * (S/p)^2, 3*tp*p*p]``, ``image_grid_thw [M, 3]``)."""
    m, c, h, w = images.shape
    gh, gw = h // patch_size, w // patch_size
    x = images.unsqueeze(1).expand(m, temporal_patch_size, c, h, w)  # a still image fills the temporal patch
    x = x.reshape(
        m, 1, temporal_patch_size, c, gh // merge_size, merge_size, patch_size, gw // merge_size, merge_size, patch_size
    )
    x = x.permute(0, 1, 4, 7, 5, 8, 3, 2, 6, 9)  # m, t, bh, bw, mh, mw, c, tp, ph, pw
    pixel_values = x.reshape(m * gh * gw, c * temporal_patch_size * patch_size * patch_size)
    grid = torch.tensor([[1, gh, gw]], dtype=torch.int64).expand(m, 3).clone()
    return pixel_values, grid


@dataclass
class BackboneConfig:
    """Config of :class:`VLMBackbone`."""

    preset: Literal["tiny", "qwen3-vl-4b"] = "tiny"
    pretrained_path: str | None = None
    # F_r, the alignment source: index into the hidden states (0 = embeddings, k = output of decoder
    # layer k, -1 = last layer). Which layer is best is not given by the paper (the paper preset's 18 is ours).
    align_layer: int = -1
    # An explicit truncated backbone: keep only the first num_layers decoder layers (the heads then read
    # layer num_layers). None keeps every layer.
    num_layers: int | None = None
    image_size: int = 64
    tiny_hidden_size: int = 64
    tiny_layers: int = 2
    # the tiny vision tower: patch size (each view reaches the language model as (image_size/patch)^2/4 tokens after
    # Qwen's 2x2 merge: 4 at 64x64 with patch 16, 16 with patch 8), width and depth
    tiny_patch_size: int = 16
    tiny_vision_hidden: int = 32
    tiny_vision_depth: int = 2
    # how the tiny vision tower embeds pixels: "patch" (Qwen's linear patch embedding: each patch token sees only its
    # own p x p pixels) or "conv" (a convolutional stem over the whole view, ViT-hybrid style, see ConvPatchStem)
    tiny_vision_stem: str = "patch"
    # OFT only: a linear readout of the last layer's image tokens (all views, flattened in order) added to every
    # action-query state, the position-specific map a CNN's flatten + linear gives; the queries' attention alone did
    # not learn to look from scratch (docs/results.md "Levers")
    image_readout: bool = False
    dtype: str = "float32"

    def __post_init__(self):
        if self.preset not in ("tiny", "qwen3-vl-4b"):
            raise ValueError(f"backbone preset must be 'tiny' or 'qwen3-vl-4b', got {self.preset!r}")
        if not isinstance(getattr(torch, self.dtype, None), torch.dtype):
            raise ValueError(f"backbone dtype {self.dtype!r} is not a torch dtype (e.g. float32, bfloat16)")
        if self.num_layers is not None and self.num_layers < 1:
            raise ValueError(f"num_layers must be >= 1 or null, got {self.num_layers}")
        if self.image_size <= 0:
            raise ValueError(f"image_size must be positive, got {self.image_size}")
        if self.tiny_vision_stem not in ("patch", "conv"):
            raise ValueError(f"tiny_vision_stem must be 'patch' or 'conv', got {self.tiny_vision_stem!r}")
        if self.tiny_vision_stem == "conv" and self.preset != "tiny":
            raise ValueError(
                "tiny_vision_stem='conv' replaces the tiny tower's patch embedding; a pretrained backbone keeps its own"
            )


class ConvPatchStem(nn.Module):
    """A convolutional stem in place of Qwen3-VL's linear patch embedding (ViT-hybrid, Dosovitskiy et al. 2021; early
    convolutions, Xiao et al. 2021): the tiny tower trains from scratch on a few dozen demos, where a patch token that
    sees only its own p x p pixels localises a 4-pixel cube poorly and a conv stem gives the locality a CNN has.

    Same interface as ``Qwen3VLVisionPatchEmbed``: ``[N, 3*tp*p*p]`` patch rows in Qwen's (image, block_h, block_w,
    merge_h, merge_w) order -> ``[N, hidden]`` in the same order. The rows are put back into ``[M, 3, S, S]`` images
    (the first temporal slice: a still image fills the temporal patch), run through log2(p) stride-2 3x3 convs
    (widths doubling up to ``hidden``) and flattened back into the patch order, so the rest of the tower (position
    embeddings, 2x2 merge, DeepStack) is unchanged.
    """

    def __init__(
        self, hidden: int, patch_size: int, merge_size: int, temporal_patch_size: int, grid: int, in_channels: int = 3
    ):
        super().__init__()
        if patch_size < 2 or patch_size & (patch_size - 1):
            raise ValueError(
                f"the conv stem downsamples by stride-2 convs: patch size must be a power of 2 >= 2, got {patch_size}"
            )
        if grid % merge_size:
            raise ValueError(f"the patch grid {grid} must be a multiple of the merge size {merge_size}")
        self.p, self.merge, self.tp, self.c, self.grid, self.embed_dim = (
            patch_size,
            merge_size,
            temporal_patch_size,
            in_channels,
            grid,
            hidden,
        )
        n = patch_size.bit_length() - 1
        layers, c_in = [], in_channels
        for i in range(n):
            w = max(hidden // 2 ** (n - 1 - i), 16)
            layers += [nn.Conv2d(c_in, w, 3, stride=2, padding=1), nn.GELU()]
            c_in = w
        self.conv = nn.Sequential(*layers, nn.Conv2d(c_in, hidden, 1))

    def forward(self, hidden_states: torch.Tensor) -> torch.Tensor:
        p, m, c, g, b = self.p, self.merge, self.c, self.grid, self.grid // self.merge
        rows = hidden_states.view(-1, c, self.tp, p, p)[:, :, 0].to(self.conv[0].weight.dtype)  # [N, C, p, p]
        # rows of one image: (block_h, block_w, merge_h, merge_w) -> [M, C, g*p, g*p]
        imgs = rows.view(-1, b, b, m, m, c, p, p).permute(0, 5, 1, 3, 6, 2, 4, 7).reshape(-1, c, g * p, g * p)
        out = self.conv(imgs)  # [M, D, g, g]
        out = out.view(out.shape[0], self.embed_dim, b, m, b, m).permute(0, 2, 4, 3, 5, 1)  # M, bh, bw, mh, mw, D
        return out.reshape(-1, self.embed_dim)


def _load_text_tokenizer(directory: str | Path | None, preset: str):
    if directory is not None and any((Path(directory) / f).exists() for f in TOKENIZER_FILES):
        from transformers import AutoTokenizer

        return _HFTokenizer(AutoTokenizer.from_pretrained(str(directory)))
    if preset == "tiny":
        return ByteTokenizer()
    raise FileNotFoundError(
        f"no tokenizer files in {directory}: download the full Qwen/Qwen3-VL-4B-Instruct repository there"
    )


def _image_stats(directory: str | Path | None) -> tuple[tuple, tuple]:
    """Normalisation of the model's own image processor (``preprocessor_config.json``), else Qwen's 0.5 / 0.5."""
    path = Path(directory) / "preprocessor_config.json" if directory is not None else None
    if path is not None and path.exists():
        raw = json.loads(path.read_text())
        return tuple(raw.get("image_mean", IMAGE_MEAN)), tuple(raw.get("image_std", IMAGE_STD))
    return IMAGE_MEAN, IMAGE_STD


class VLMBackbone(nn.Module):
    """Qwen3-VL reading the current views and the instruction (shapes in the module docstring):
    ``pixels [B, V, 3, R, R] uint8, instructions list[str]
    -> (vlm_states, vlm_mask, vlm_output[, action_query_states])``.

    ``action_queries`` (H > 0 for the OFT head) appends H learnable query tokens to every prompt.
    ``hf_config`` (a ``Qwen3VLConfig.to_dict()``) builds the architecture without weights (loading a
    student checkpoint); ``tokenizer_dir`` overrides where the tokenizer and image-processor config are read.
    """

    def __init__(
        self,
        config: BackboneConfig,
        action_queries: int = 0,
        device: str | torch.device | None = None,
        hf_config: dict | None = None,
        tokenizer_dir: str | Path | None = None,
    ):
        super().__init__()
        from transformers import Qwen3VLConfig, Qwen3VLForConditionalGeneration

        self.config = c = config
        torch_dtype = getattr(torch, c.dtype)
        source = tokenizer_dir if tokenizer_dir is not None else c.pretrained_path
        if hf_config is not None:
            with torch.device(device or "cpu"):
                self.vlm = Qwen3VLForConditionalGeneration(Qwen3VLConfig.from_dict(hf_config)).to(torch_dtype)
        elif c.pretrained_path is not None:
            if not Path(c.pretrained_path).is_dir():
                raise FileNotFoundError(
                    f"pretrained_path {c.pretrained_path} is not a directory: point it at a local "
                    "Qwen/Qwen3-VL-4B-Instruct download (config.json, weights, tokenizer files)"
                )
            self.vlm = Qwen3VLForConditionalGeneration.from_pretrained(c.pretrained_path, dtype=torch_dtype)
        elif c.preset == "tiny":
            with torch.device(device or "cpu"):
                self.vlm = Qwen3VLForConditionalGeneration(
                    tiny_qwen3_vl_config(
                        c.tiny_hidden_size,
                        c.tiny_layers,
                        vision_hidden=c.tiny_vision_hidden,
                        vision_depth=c.tiny_vision_depth,
                        patch_size=c.tiny_patch_size,
                        grid=c.image_size // c.tiny_patch_size,
                    )
                ).to(torch_dtype)
        else:
            if str(device) != "meta":
                raise FileNotFoundError(
                    "the qwen3-vl-4b backbone needs pretrained_path=<local dir of Qwen/Qwen3-VL-4B-Instruct> "
                    "(`huggingface-cli download Qwen/Qwen3-VL-4B-Instruct --local-dir <dir>` on a machine with "
                    "network access); only device='meta' builds it without weights."
                )
            with torch.device("meta"):
                self.vlm = Qwen3VLForConditionalGeneration(qwen3_vl_4b_config()).to(torch_dtype)
        if c.tiny_vision_stem == "conv":
            vc = self.vlm.config.vision_config
            with torch.device(device or "cpu"):
                self.vlm.model.visual.patch_embed = ConvPatchStem(
                    vc.hidden_size,
                    vc.patch_size,
                    vc.spatial_merge_size,
                    vc.temporal_patch_size,
                    c.image_size // vc.patch_size,
                ).to(torch_dtype)
        self.text_tokenizer = (
            None
            if str(device) == "meta" and source is None and c.preset != "tiny"
            else _load_text_tokenizer(source, c.preset)
        )
        text_cfg = self.vlm.config.text_config
        if c.num_layers is not None:
            layers = self.vlm.model.language_model.layers
            if c.num_layers > len(layers):
                raise ValueError(f"num_layers {c.num_layers} > the backbone's {len(layers)} layers")
            if len(layers) > c.num_layers:  # a saved truncated model already has num_layers layers
                self.vlm.model.language_model.layers = nn.ModuleList(list(layers)[: c.num_layers])
                text_cfg.num_hidden_layers = c.num_layers
                if getattr(text_cfg, "layer_types", None):
                    text_cfg.layer_types = text_cfg.layer_types[: c.num_layers]
        self.num_layers = len(self.vlm.model.language_model.layers)
        if not -(self.num_layers + 1) <= c.align_layer <= self.num_layers:
            raise ValueError(
                f"align_layer {c.align_layer} is outside the backbone's hidden states 0..{self.num_layers} "
                f"(or -1..-{self.num_layers + 1})"
            )
        vc = self.vlm.config.vision_config
        self.patch_size, self.merge_size, self.temporal_patch_size = (
            vc.patch_size,
            vc.spatial_merge_size,
            vc.temporal_patch_size,
        )
        if c.image_size % (self.patch_size * self.merge_size):
            raise ValueError(
                f"image_size {c.image_size} must be a multiple of patch*merge = {self.patch_size * self.merge_size}"
            )
        self.image_size = c.image_size
        self.hidden_size = text_cfg.hidden_size
        self.tokens_per_image = (c.image_size // self.patch_size) ** 2 // self.merge_size**2
        self.num_action_queries = action_queries
        if action_queries:
            with torch.device(device or "cpu"):
                self.action_queries = nn.Parameter(
                    torch.randn(action_queries, self.hidden_size, dtype=torch_dtype) * 0.02
                )
        self.image_readout = None
        if c.image_readout:
            if not action_queries:
                raise ValueError(
                    "image_readout adds the image tokens' readout to the OFT head's action queries: use head=oft"
                )
            with torch.device(device or "cpu"):  # the data contract's views (keys.VIEWS), each tokens_per_image tokens
                self.image_readout = nn.Linear(
                    len(keys.VIEWS) * self.tokens_per_image * self.hidden_size, self.hidden_size, dtype=torch_dtype
                )
        mean, std = _image_stats(source)
        self.register_buffer("image_mean", torch.tensor(mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("image_std", torch.tensor(std).view(1, 3, 1, 1), persistent=False)

    def preprocess_images(self, pixels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``[B, V, 3, R, R] uint8 -> (pixel_values [B*V*P, 3*tp*p*p], image_grid_thw [B*V, 3])``."""
        imgs = pixels.reshape(-1, *pixels.shape[-3:]).float() / 255.0
        if imgs.shape[-1] != self.image_size or imgs.shape[-2] != self.image_size:
            imgs = nn.functional.interpolate(
                imgs, size=(self.image_size, self.image_size), mode="bicubic", align_corners=False, antialias=True
            ).clamp(0, 1)
        imgs = (imgs - self.image_mean) / self.image_std
        return patchify_images(imgs, self.patch_size, self.merge_size, self.temporal_patch_size)

    def build_input_ids(
        self, instructions: Sequence[str], num_views: int
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Right-padded prompt ids ``[B, L]``, attention mask ``[B, L]`` and action-query mask ``[B, L]``
        (prompt, then the H query placeholders)."""
        cfg = self.vlm.config
        tok = self.text_tokenizer
        if isinstance(tok, ByteTokenizer):  # the tiny vocabulary has no chat-template tokens
            image = (
                [cfg.vision_start_token_id] + [cfg.image_token_id] * self.tokens_per_image + [cfg.vision_end_token_id]
            )
            prompts = [image * num_views + tok(text) for text in instructions]
        else:
            image_token = tok.tok.convert_ids_to_tokens(cfg.image_token_id)
            prompts = [tok.prompt(text, num_views, image_token, self.tokens_per_image) for text in instructions]
        h = self.num_action_queries
        length = max(len(p) for p in prompts) + h
        ids = torch.full((len(prompts), length), tok.pad_token_id, dtype=torch.int64)
        mask = torch.zeros((len(prompts), length), dtype=torch.int64)
        queries = torch.zeros((len(prompts), length), dtype=torch.bool)
        for i, p in enumerate(prompts):
            ids[i, : len(p)] = torch.tensor(p)
            mask[i, : len(p) + h] = 1
            queries[i, len(p) : len(p) + h] = True
        return ids, mask, queries

    def forward(self, pixels: torch.Tensor, instructions):
        instructions = list(instructions.tolist() if hasattr(instructions, "tolist") else instructions)
        if isinstance(instructions, str) or len(instructions) != pixels.shape[0]:
            raise ValueError(f"need one instruction per sample ({pixels.shape[0]}), got {instructions!r}")
        device = pixels.device
        pixel_values, grid = self.preprocess_images(pixels)
        ids, mask, queries = (t.to(device) for t in self.build_input_ids(instructions, pixels.shape[1]))
        hook = None
        if self.num_action_queries:
            q = self.action_queries

            def place_queries(module, args, out):  # query placeholder ids -> the learnable query embeddings
                src = q.to(out.dtype).unsqueeze(0).expand(out.shape[0], -1, -1)
                return out.masked_scatter(queries.unsqueeze(-1), src)

            hook = self.vlm.model.get_input_embeddings().register_forward_hook(place_queries)
        try:
            out = self.vlm.model(
                input_ids=ids,
                attention_mask=mask,
                pixel_values=pixel_values.to(device, self.vlm.dtype),
                image_grid_thw=grid.to(device),
                mm_token_type_ids=(ids == self.vlm.config.image_token_id).long(),
                output_hidden_states=True,
                use_cache=False,
            )
        finally:
            if hook is not None:
                hook.remove()
        states, last = out.hidden_states[self.config.align_layer], out.last_hidden_state
        prompt_mask = mask.bool() & ~queries
        if not self.num_action_queries:
            return states, prompt_mask, last
        query_states = last[queries].view(pixels.shape[0], self.num_action_queries, -1)
        if self.image_readout is not None:
            image = last[ids == self.vlm.config.image_token_id].view(pixels.shape[0], -1)  # [B, V * tokens * D]
            query_states = query_states + self.image_readout(image).unsqueeze(1)
        return states, prompt_mask, last, query_states


@dataclass
class AdapterConfig:
    """Config of :class:`Adapter`. Its input width is the backbone's hidden size (derived)."""

    width: int = 64
    out_dim: int = 64  # must equal the teacher's M_f width D (checked by the align loss)
    num_queries: int = 80  # N_a: the teacher's M_f is pooled to this many tokens
    layers: int = 2
    heads: int = 4

    def __post_init__(self):
        if self.width % self.heads:
            raise ValueError(f"adapter width {self.width} must be divisible by heads {self.heads}")
        if min(self.out_dim, self.num_queries, self.layers) < 1:
            raise ValueError("adapter out_dim, num_queries and layers must be >= 1")


class Adapter(nn.Module):
    """Lightweight Transformer adapter: ``F_r [B, L, D_vlm] (+mask) -> F_a [B, N_a, D]`` with learnable queries."""

    def __init__(self, config: AdapterConfig, in_dim: int):
        super().__init__()
        c = self.config = config
        self.in_proj = nn.Linear(in_dim, c.width)
        self.queries = nn.Parameter(torch.randn(1, c.num_queries, c.width) * 0.02)
        self.blocks = CrossAttentionStack(c.width, c.layers, c.heads)
        self.out = nn.Linear(c.width, c.out_dim)
        self.num_queries = c.num_queries

    def forward(self, vlm_states: torch.Tensor, vlm_mask: torch.Tensor | None = None) -> torch.Tensor:
        ctx = self.in_proj(vlm_states.to(self.in_proj.weight.dtype))
        q = self.queries.expand(ctx.shape[0], -1, -1)
        return self.out(self.blocks(q, ctx, vlm_mask))


@dataclass
class StudentConfig:
    """Config of :class:`StudentVLA`: backbone, adapter and one action head (its ``kind`` says which)."""

    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    adapter: AdapterConfig = field(default_factory=AdapterConfig)
    head: HeadConfig = field(default_factory=FlowHeadConfig)
    # > 0: a linear head on the mean action-query state predicting that many privileged state values (align's
    # state_aux_weight: the object positions, training only; acting never calls it). OFT only (it has the queries)
    state_aux_dim: int = 0

    def __post_init__(self):
        if isinstance(self.backbone, dict):
            self.backbone = BackboneConfig(**self.backbone)
        if isinstance(self.adapter, dict):
            self.adapter = AdapterConfig(**self.adapter)
        if isinstance(self.head, dict):
            self.head = head_config(self.head)
        if isinstance(self.head, OFTHeadConfig) and self.head.reads != "queries":
            raise ValueError("the student's OFT head reads the VLM's action-query tokens: set head.reads='queries'")
        if self.state_aux_dim < 0 or (self.state_aux_dim and not isinstance(self.head, OFTHeadConfig)):
            raise ValueError(
                f"state_aux_dim={self.state_aux_dim}: the auxiliary state head reads the OFT head's action queries; "
                "use head=oft with state_aux_dim >= 1 (or 0: off)"
            )


class StudentVLA(nn.Module):
    """Container of the student's three parts; the graphs in :mod:`fvla_rl.models.graphs` wire them."""

    KIND = "student"

    def __init__(
        self,
        config: StudentConfig,
        device: str | torch.device | None = None,
        hf_config: dict | None = None,
        tokenizer_dir: str | Path | None = None,
    ):
        super().__init__()
        self.config = config
        queries = config.head.horizon if isinstance(config.head, OFTHeadConfig) else 0
        self.backbone = VLMBackbone(
            config.backbone, action_queries=queries, device=device, hf_config=hf_config, tokenizer_dir=tokenizer_dir
        )
        with torch.device(device or "cpu"):
            self.adapter = Adapter(config.adapter, self.backbone.hidden_size)
            self.head = build_action_head(config.head, self.backbone.hidden_size)
            self.state_head = (
                nn.Linear(self.backbone.hidden_size, config.state_aux_dim) if config.state_aux_dim else None
            )

    def save_pretrained(self, directory: str | Path, extra: dict | None = None) -> Path:
        """The project's model format (:mod:`fvla_rl.models.checkpoint`), plus the tokenizer and image-processor
        config of a real backbone under ``<dir>/tokenizer``."""
        d = Path(directory)
        tok = self.backbone.text_tokenizer
        if isinstance(tok, _HFTokenizer):
            tok.tok.save_pretrained(d / "tokenizer")
            src = Path(self.config.backbone.pretrained_path or "") / "preprocessor_config.json"
            if src.is_file():
                (d / "tokenizer" / src.name).write_bytes(src.read_bytes())
        config = {"student": asdict(self.config), "vlm": self.backbone.vlm.config.to_dict()}
        return save_model(d, self.KIND, config, self, extra)

    @classmethod
    def from_pretrained(cls, directory: str | Path, device: str = "cpu") -> "StudentVLA":
        d = Path(directory)
        raw = read_config(d, cls.KIND)
        config = StudentConfig(**raw["config"]["student"])
        tok_dir = d / "tokenizer" if (d / "tokenizer").is_dir() else None
        student = cls(config, hf_config=raw["config"]["vlm"], tokenizer_dir=tok_dir)
        return load_weights(student, d, device)
