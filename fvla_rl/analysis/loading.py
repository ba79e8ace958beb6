"""What the analysis commands share (``fvla analyze NAME``, docs/analyses.md): reading model directories, their run's
held-out split, the window grid of a store, the teacher's tokenizer and latent cache, and labels.

A model directory is read cheaply first (:func:`open_entry`: its config, run, store and clip geometry) so that every
user error (a missing store, another kind of model, a tokenizer that does not load) is one line before anything heavy
is built. Every error here is an :class:`AnalysisError` (or the ``CheckpointError`` / ``StoreError`` of the layers
below), which the commands print as one line with exit status 2.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import torch

from fvla_rl import keys
from fvla_rl.data.store import EpisodeStore
from fvla_rl.models.checkpoint import read_config

KINDS = ("jvpm", "student")


class AnalysisError(RuntimeError):
    """A user error of the analysis: the message says what was expected and what to run."""


def run_dir_of(model_dir: Path) -> Path | None:
    """The training run a model directory belongs to (``<run>/model``, ``<run>/model_best``,
    ``<run>/checkpoints/step-X/model``): where its resolved ``config.json`` and ``split.json`` are."""
    for run in (model_dir.parent, model_dir.parent.parent.parent):
        if (run / "split.json").is_file() and (run / "config.json").is_file():
            return run
    return None


def read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return {}


def held_out_episodes(store: EpisodeStore, run: Path | None, holdout_fraction: float | None) -> tuple[list[int], str]:
    """The held-out episode ids of ``store`` for a model: its run's split (one store or a mixture), else
    split_episodes."""
    from fvla_rl.data.clips import split_episodes
    from fvla_rl.stages.policy_training import PolicyTrainConfig

    same = lambda path: bool(path) and Path(path).resolve() == Path(store.path).resolve()  # noqa: E731
    if holdout_fraction is None and run is not None:
        split = read_json(run / "split.json")
        if "held_out_episodes" in split and same(
            read_json(run / "config.json").get("store")
        ):  # not another store's ids
            return list(split["held_out_episodes"]), f"{run / 'split.json'}"
        for entry in split.get("stores", []):
            if same(entry.get("path")):
                return list(entry["held_out_episodes"]), f"{run / 'split.json'} ({entry.get('name')})"
    if holdout_fraction is None:
        holdout_fraction = read_json(run / "config.json").get("holdout_fraction") if run is not None else None
    fraction = PolicyTrainConfig.holdout_fraction if holdout_fraction is None else float(holdout_fraction)
    return split_episodes(store, fraction)[1], f"split_episodes(holdout_fraction={fraction})"


def full_chunk_windows(store: EpisodeStore, episodes: list[int], stride: int, chunk: int) -> torch.Tensor:
    """Storage rows ``[W]`` of the window starts of ``episodes`` every ``stride`` frames whose ``chunk`` actions all lie
    inside the episode (``action_mask`` all True).

    Windows within ``chunk - 1`` frames of an episode end are left out rather than compared over their valid prefix
    (:mod:`fvla_rl.analysis.paac`: a DTW over a shorter prefix is smaller for being shorter, and the zero padding is no
    executed command); this drops the last ``chunk - 1`` frames of each episode from the analysis.
    """
    from fvla_rl.data.clips import window_starts

    starts = window_starts(store, episodes, stride)
    ends = torch.zeros(max(e.id for e in store.meta.episodes) + 1, dtype=torch.int64)
    for e in store.meta.episodes:
        ends[e.id] = e.start + e.length
    episode = store.column(keys.EPISODE)[starts]
    return starts[starts + chunk <= ends[episode]]


def pick_windows(starts: torch.Tensor, n: int, seed: int) -> torch.Tensor:
    """``min(n, W)`` of the starts ``[W]``, drawn without replacement by ``seed``, in storage order."""
    pick = torch.randperm(starts.numel(), generator=torch.Generator().manual_seed(seed))[:n]
    return starts[pick.sort().values]


@dataclass
class ModelEntry:
    """A model directory as the command reads it, before anything heavy is loaded."""

    directory: Path
    label: str
    kind: str
    raw: dict
    run: Path | None
    store: EpisodeStore
    chunk: int
    stride: int | None
    horizon: int
    frames: int | None


def open_entry(
    directory: str,
    label: str,
    store_arg: str | None,
    stride: int | None,
    horizon: int | None,
    frames: int | None,
    kinds: tuple[str, ...] = KINDS,
) -> ModelEntry:
    """The model directory ``directory`` with its run, store and clip geometry; nothing heavy is loaded."""
    d = Path(directory)
    raw = read_config(d, kinds)  # CheckpointError: not a model, or another kind
    run = run_dir_of(d)
    run_cfg = read_json(run / "config.json") if run is not None else {}
    store_path = store_arg or raw.get("extra", {}).get("store") or run_cfg.get("store")
    if not store_path:
        raise AnalysisError(
            f"{d} does not record the episode store it was trained on (config.json extra.store, or a run "
            f"config.json beside it): pass --store STORE."
        )
    store = EpisodeStore.open(store_path)
    cfg = raw["config"]["jvpm" if raw["kind"] == "jvpm" else "student"]
    if raw["kind"] == "student" and stride is None:
        from fvla_rl.stages.policy_training import PolicyTrainConfig

        stride = int(run_cfg.get("window_stride", PolicyTrainConfig.window_stride))
    return ModelEntry(
        d,
        label,
        raw["kind"],
        raw,
        run,
        store,
        int(cfg["head"]["horizon"]),
        stride,
        int(horizon if horizon is not None else run_cfg.get("horizon", 17)),
        frames if frames is not None else run_cfg.get("frames"),
    )


def load_tokenizer(entry: ModelEntry):
    """(tokenizer dir, :class:`~fvla_rl.models.tokenizer.VideoTokenizer`) a teacher was pretrained with, for its clip
    geometry (``config.json`` ``extra.tokenizer_dir``, else the store's fitted compact VAE); AnalysisError when it does
    not load."""
    from fvla_rl.data.clips import frame_offsets
    from fvla_rl.models.tokenizer import TokenizerConfig, build_tokenizer, recorded_options

    extra = entry.raw.get("extra", {})
    tok_dir = extra.get("tokenizer_dir") or str(Path(entry.store.path) / "tokenizer" / "compact")
    try:
        tokenizer = build_tokenizer(
            TokenizerConfig(
                pretrained_path=tok_dir,
                clip_frames=len(frame_offsets(entry.horizon, entry.frames)),
                **recorded_options(extra),
            )
        )
    except FileNotFoundError as exc:
        raise AnalysisError(
            f"{entry.directory} was pretrained with the tokenizer {tok_dir}, which does not load: {exc}"
        ) from None
    return tok_dir, tokenizer


def teacher_tokens(entry: ModelEntry) -> int:
    """How many clip tokens a teacher reads a window (its saved :class:`~fvla_rl.models.gating.TokenLayout`)."""
    layout = entry.raw["config"]["layout"]
    return layout["views"] * layout["latent_frames"] * layout["spatial_h"] * layout["spatial_w"]


def teacher_source(entry: ModelEntry):
    """(tokenizer dir, latent cache) of a teacher on its store; AnalysisError with the build command when absent."""
    from fvla_rl.data.latents import store_latent_cache

    tok_dir, tokenizer = load_tokenizer(entry)
    try:
        cache = store_latent_cache(entry.store, tokenizer, entry.horizon, entry.frames, tok_dir)
    except FileNotFoundError as exc:
        raise AnalysisError(
            f"{entry.directory}: {str(exc).split(', or train with')[0]} (the teacher's tokenizer {tok_dir}; "
            "--horizon/--frames must be the pretraining run's)."
        ) from None
    tokens, want = cache.meta["shapes"][keys.CLIP_TOKENS][0], teacher_tokens(entry)
    if tokens != want:
        raise AnalysisError(
            f"the latent cache {cache.path} holds {tokens} tokens a window, "
            f"the teacher {entry.directory} reads {want}: "
            "it was pretrained on clips of another geometry (--horizon/--frames, resolution)."
        )
    return tok_dir, cache


def default_labels(dirs: list[str]) -> list[str]:
    """Each model directory's name, or its run's name for the generic ``model`` / ``model_best``; duplicates
    numbered."""
    names = [
        Path(d).resolve().parent.name if Path(d).resolve().name in ("model", "model_best") else Path(d).resolve().name
        for d in dirs
    ]
    return [f"{n}{i}" if names.count(n) > 1 else n for i, n in enumerate(names)]
