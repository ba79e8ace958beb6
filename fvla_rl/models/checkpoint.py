"""One on-disk format for every model of fvla_rl (the pretrain JVPM model, the teacher it becomes, the student).

    <dir>/config.json                 {"format": "fvla_rl.model", "version": 1, "kind": ..., "config": {...},
                                       "weights": "model-<sha256[:16]>.safetensors", "extra": {...}}
    <dir>/model-<sha>.safetensors     the module's state dict (safetensors; tied weights stored once)

``config.json`` is the commit point: the weights file is written first under a name derived from its
content, then ``config.json`` is replaced atomically, then weights files it no longer names are
deleted. A kill at any instant leaves a directory whose ``config.json`` names a complete weights file.
Training-run state (optimizer, scheduler, RNG, sampler) is not part of a model directory; the run
checkpoints of the training stages wrap it.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any

from torch import nn

from fvla_rl.atomic import atomic_write_json, fsync_dir

FORMAT = "fvla_rl.model"
VERSION = 1
CONFIG = "config.json"


class CheckpointError(RuntimeError):
    """A model directory that is missing, of another kind, or does not fit the module built from its config."""


def save_model(
    directory: str | os.PathLike, kind: str, config: dict, module: nn.Module, extra: dict | None = None
) -> Path:
    """Write ``module``'s weights and the JSON ``config`` it is rebuilt from into ``directory``."""
    from safetensors.torch import save_model as st_save

    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".weights.", suffix=".tmp", dir=d)
    os.close(fd)
    try:
        st_save(module, tmp)  # handles tied (shared) tensors, unlike safetensors.torch.save_file
        h = hashlib.sha256()
        with open(tmp, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
            os.fsync(f.fileno())
        name = f"model-{h.hexdigest()[:16]}.safetensors"
        os.replace(tmp, d / name)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    fsync_dir(d)
    atomic_write_json(
        d / CONFIG,
        {"format": FORMAT, "version": VERSION, "kind": kind, "config": config, "weights": name, "extra": extra or {}},
    )
    for old in d.glob("model-*.safetensors"):
        if old.name != name:
            old.unlink(missing_ok=True)
    return d


def read_config(directory: str | os.PathLike, kind: str | tuple[str, ...] | None = None) -> dict[str, Any]:
    """The parsed ``config.json`` of a model directory, checked for format and (optionally) kind: one name or
    several."""
    d = Path(directory)
    path = d / CONFIG
    if not path.exists():
        hint = " (it is a file: pass the model directory)" if d.is_file() else ""
        raise CheckpointError(
            f"no fvla_rl model at {d}: expected {path}{hint}. Point to a directory written by "
            "a training stage or by save_pretrained()."
        )
    try:
        raw = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise CheckpointError(
            f"{path} is not valid JSON ({e}); the model directory is damaged: restore it or retrain."
        ) from None
    if raw.get("format") != FORMAT:
        raise CheckpointError(
            f"{path} is not an fvla_rl model config (format {raw.get('format')!r}, expected {FORMAT!r})."
        )
    if raw.get("version", 0) > VERSION:
        raise CheckpointError(
            f"{path} has format version {raw['version']}; this fvla_rl reads up to {VERSION}: upgrade fvla_rl."
        )
    kinds = (kind,) if isinstance(kind, str) else kind
    if kinds is not None and raw.get("kind") not in kinds:
        raise CheckpointError(
            f"{d} holds a {raw.get('kind')!r} model, expected a {' or '.join(map(repr, kinds))} model."
        )
    if not (d / raw.get("weights", "")).is_file():
        raise CheckpointError(
            f"{d / raw.get('weights', '?')} named by {path} is missing: the model directory is incomplete."
        )
    return raw


def load_weights(module: nn.Module, directory: str | os.PathLike, device: str = "cpu") -> nn.Module:
    """Load the weights named by ``directory/config.json`` into ``module`` (strict; clear error on mismatch)."""
    from safetensors import safe_open
    from safetensors.torch import load_model as st_load

    d = Path(directory)
    raw = read_config(d)
    path = d / raw["weights"]
    own = module.state_dict()
    with safe_open(str(path), framework="pt") as f:
        stored = {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}
    wrong = [
        f"{k}: stored {stored[k]}, model {tuple(own[k].shape)}"
        for k in stored
        if k in own and tuple(own[k].shape) != stored[k]
    ]
    if wrong:
        raise CheckpointError(
            f"{path} does not fit the model built from {d / CONFIG} ({len(wrong)} tensors of another "
            f"shape, e.g. {wrong[0]}): the checkpoint was written by another model shape; use its own "
            "config.json unchanged or retrain."
        )
    missing, unexpected = st_load(module, str(path), strict=False, device=device)
    # safetensors drops one of each pair of tied tensors on save; the module re-ties them itself
    missing = [k for k in missing if k not in _tied_names(module)]
    if missing or unexpected:
        raise CheckpointError(
            f"{path} does not match the model built from {d / CONFIG}: missing {missing[:3]}"
            f"{'...' if len(missing) > 3 else ''}, unexpected {unexpected[:3]}{'...' if len(unexpected) > 3 else ''}."
        )
    return module


def _tied_names(module: nn.Module) -> set[str]:
    """Names of parameters that share storage with an earlier one (safetensors stores one of them)."""
    seen, tied = {}, set()
    for name, t in module.state_dict(keep_vars=True).items():
        key = (t.untyped_storage().data_ptr(), t.storage_offset(), tuple(t.shape)) if t.device.type != "meta" else None
        if key is not None and key in seen:
            tied.add(name)
            tied.add(seen[key])
        elif key is not None:
            seen[key] = name
    return tied
