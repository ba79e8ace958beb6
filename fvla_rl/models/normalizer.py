"""Action and proprio normalisation, on TorchRL's VLA toolkit.

Per-store statistics are a ``torchrl.data.vla.RobotDatasetMetadata`` (action statistics, control frequency,
camera/state keys; built by :func:`fvla_rl.data.stats.store_statistics`) plus the proprio mean/std, which
that container does not carry. The maps are ``torchrl.envs.transforms.ActionScaling`` instances
(``from_metadata`` / ``from_stats``):

    mode "quantile" (default; OpenVLA / LeRobot style): [q01, q99] -> [-1, 1] per action dimension
    mode "mean_std": (a - mean) / std

    training:  action_chunk -> normalised (padded steps stay 0), proprio -> (p - mean) / std
    rollout:   the head's chunk -> denormalised into the env's units

Dimensions whose range (or std) is below ``MIN_SCALE`` are left unscaled (scale 1, only shifted): a
constant dimension, e.g. the binary gripper in a store where it never closes, would otherwise be blown up
by 1/eps. Quantile-normalised actions outside [q01, q99] fall outside [-1, 1]; they are not clipped.

The statistics travel with every checkpoint as JSON (:meth:`Normalizer.to_dict`), so a checkpoint evaluated
on another store keeps the statistics it was trained with.
"""

from __future__ import annotations

from typing import Literal

import torch
from tensordict import TensorDictBase
from torch import nn

from fvla_rl import keys

NormMode = Literal["quantile", "mean_std"]
MIN_SCALE = 1e-4


class Normalizer(nn.Module):
    """``metadata``: RobotDatasetMetadata with ``action_low/high`` (quantile) or ``action_mean/std`` (mean_std)."""

    def __init__(self, metadata, proprio_mean: torch.Tensor | None = None, proprio_std: torch.Tensor | None = None):
        super().__init__()
        from torchrl.envs.transforms import ActionScaling

        self.metadata = metadata
        self.action = ActionScaling.from_metadata(metadata, in_keys_inv=[], in_keys=[keys.ACTION_CHUNK], eps=MIN_SCALE)
        self.proprio = None
        if proprio_mean is not None:
            std = torch.as_tensor(proprio_std, dtype=torch.float32)
            std = torch.where(std < MIN_SCALE, torch.ones_like(std), std)
            self.proprio = ActionScaling.from_stats(
                mean=torch.as_tensor(proprio_mean, dtype=torch.float32), std=std, in_keys_inv=[], in_keys=[keys.PROPRIO]
            )

    @classmethod
    def from_stats(
        cls, mode: NormMode, action: dict, proprio: dict | None = None, dataset_id: str = "store", **meta
    ) -> "Normalizer":
        """Build from plain statistics: ``action`` has ``low``/``high`` (quantile) or ``mean``/``std`` (mean_std)."""
        from torchrl.data.vla import RobotDatasetMetadata

        if mode == "quantile":
            low, high = (torch.as_tensor(action[k], dtype=torch.float32) for k in ("low", "high"))
            narrow = (high - low) < 2 * MIN_SCALE
            mid = (low + high) / 2
            low, high = torch.where(narrow, mid - 1, low), torch.where(narrow, mid + 1, high)
            stats = dict(action_low=low, action_high=high)
        elif mode == "mean_std":
            mean, std = (torch.as_tensor(action[k], dtype=torch.float32) for k in ("mean", "std"))
            stats = dict(action_mean=mean, action_std=torch.where(std < MIN_SCALE, torch.ones_like(std), std))
        else:
            raise ValueError(f"normalisation mode must be 'quantile' or 'mean_std', got {mode!r}")
        dim = int(next(iter(stats.values())).numel())
        metadata = RobotDatasetMetadata(
            dataset_id, action_dim=dim, state_key=keys.PROPRIO, action_key=keys.ACTION, **stats, **meta
        )
        p = proprio or {}
        return cls(metadata, p.get("mean"), p.get("std"))

    @property
    def mode(self) -> NormMode:
        return "mean_std" if self.metadata.action_mean is not None else "quantile"

    def normalize_actions(self, actions: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """``[..., A]`` env units -> normalised; steps where ``mask [...]`` is False stay exactly 0."""
        out = self.action.normalize(actions)
        return out if mask is None else out * mask.unsqueeze(-1).to(out.dtype)

    def denormalize_actions(self, actions: torch.Tensor) -> torch.Tensor:
        return self.action.denormalize(actions)

    def normalize_proprio(self, proprio: torch.Tensor) -> torch.Tensor:
        return proprio if self.proprio is None else self.proprio.normalize(proprio)

    def proprio_mean(self, td: TensorDictBase) -> torch.Tensor:
        """``[B, P]``: the proprio that normalises to 0 for each sample of ``td`` (what a dropped proprio becomes)."""
        if self.proprio is None:
            raise ValueError(
                "this normaliser has no proprio statistics, so no proprio mean: it was built from a store "
                "without proprio (train with proprio_dropout=0, or proprio=false)"
            )
        proprio = td.get(keys.PROPRIO)
        return self.proprio.loc.to(proprio).expand_as(proprio)

    def normalize_batch(self, td: TensorDictBase) -> TensorDictBase:
        """A clip batch for the losses: its action chunk (and proprio, if present) normalised, in place."""
        td.set(keys.ACTION_CHUNK, self.normalize_actions(td.get(keys.ACTION_CHUNK), td.get(keys.ACTION_MASK, None)))
        if keys.PROPRIO in td.keys():
            td.set(keys.PROPRIO, self.normalize_proprio(td.get(keys.PROPRIO)))
        return td

    def to_dict(self) -> dict:
        """JSON-able statistics (what checkpoints store)."""
        import json

        out = {"metadata": json.loads(self.metadata.to_json())}
        if self.proprio is not None:
            out["proprio"] = {"mean": self.proprio.loc.tolist(), "std": self.proprio.scale.tolist()}
        return out

    @classmethod
    def from_dict(cls, d: dict) -> "Normalizer":
        import json

        from torchrl.data.vla import RobotDatasetMetadata

        p = d.get("proprio") or {}
        return cls(RobotDatasetMetadata.from_json(json.dumps(d["metadata"])), p.get("mean"), p.get("std"))


class StoreNormalizers(nn.Module):
    """One :class:`Normalizer` per store of a training mixture (:mod:`fvla_rl.data.mixture`).

    Training: :meth:`normalize_batch` normalises each sample with the statistics of its own store
    (``store_index [B]``), so a store's actions map to [-1, 1] by its own q01/q99 whatever the others hold.
    Acting: :meth:`for_task` picks the normaliser of the store that holds the task; a task held by
    several stores takes the one with the largest weight (the first listed on a tie), since that store's
    data shaped the policy most; a task held by none is refused unless ``store=`` names a store.
    """

    def __init__(self, normalizers: list[Normalizer], names: list[str], weights: list[float], tasks: list[list[str]]):
        super().__init__()
        if not (len(normalizers) == len(names) == len(weights) == len(tasks)) or not normalizers:
            raise ValueError("StoreNormalizers needs one name, weight and task list per normaliser (at least one)")
        self.normalizers = nn.ModuleList(normalizers)
        self.names, self.weights, self.tasks = list(names), [float(w) for w in weights], [list(t) for t in tasks]

    def normalize_batch(self, td: TensorDictBase) -> TensorDictBase:
        """A mixture clip batch for the losses: each sample's chunk (and proprio) by its store's statistics, in
        place."""
        if keys.STORE_INDEX not in td.keys():
            raise KeyError(
                f"the batch has no {keys.STORE_INDEX!r}: a StoreNormalizers normalises mixture batches "
                "(fvla_rl.data.mixture.MixtureSource); a one-store batch takes that store's Normalizer"
            )
        chunk, mask = td.get(keys.ACTION_CHUNK), td.get(keys.ACTION_MASK, None)
        has_proprio = keys.PROPRIO in td.keys()
        proprio = td.get(keys.PROPRIO) if has_proprio else None
        new_chunk, new_proprio = chunk.clone(), (proprio.clone() if has_proprio else None)
        for norm, sel in self._by_store(td):
            new_chunk[sel] = norm.normalize_actions(chunk[sel], None if mask is None else mask[sel]).to(chunk.dtype)
            if has_proprio:
                new_proprio[sel] = norm.normalize_proprio(proprio[sel]).to(proprio.dtype)
        td.set(keys.ACTION_CHUNK, new_chunk)
        if has_proprio:
            td.set(keys.PROPRIO, new_proprio)
        return td

    def proprio_mean(self, td: TensorDictBase) -> torch.Tensor:
        """``[B, P]``: each sample's store's proprio mean (normalises to 0)."""
        out = td.get(keys.PROPRIO).clone()
        for norm, sel in self._by_store(td):
            out[sel] = norm.proprio_mean(td[sel])
        return out

    def _by_store(self, td: TensorDictBase):
        """``(normaliser, sample mask [B])`` of each store that has samples in the mixture batch ``td``."""
        which = td.get(keys.STORE_INDEX)
        for i, norm in enumerate(self.normalizers):
            sel = which == i
            if bool(sel.any()):
                yield norm, sel

    def for_task(self, task: str | None, store: str | None = None) -> Normalizer:
        """The normaliser to act on ``task`` with (rule in the class docstring); ``store``: a store name, forced."""
        if store is not None:
            if store not in self.names:
                raise ValueError(f"no store {store!r} among this policy's stores {self.names}")
            return self.normalizers[self.names.index(store)]
        holders = [i for i, t in enumerate(self.tasks) if task in t]
        if not holders:
            listed = "; ".join(f"{n} (weight {w:.2f}): {t}" for n, w, t in zip(self.names, self.weights, self.tasks))
            raise ValueError(
                f"task {task!r} is in none of the stores this policy was trained on ({listed}): say whose "
                "action statistics to act with, e.g. evaluate normalizer_store=" + self.names[0]
            )
        return self.normalizers[max(holders, key=lambda i: (self.weights[i], -i))]

    def to_dict(self) -> dict:
        return {
            "stores": [
                {"name": n, "weight": w, "tasks": t, "normalizer": norm.to_dict()}
                for n, w, t, norm in zip(self.names, self.weights, self.tasks, self.normalizers)
            ]
        }

    @classmethod
    def from_dict(cls, d: dict) -> "StoreNormalizers":
        s = d["stores"]
        return cls(
            [Normalizer.from_dict(x["normalizer"]) for x in s],
            [x["name"] for x in s],
            [x["weight"] for x in s],
            [x["tasks"] for x in s],
        )


def normalizer_extra(normalizer: Normalizer | StoreNormalizers) -> dict:
    """What a model directory's ``config.json`` ``extra`` holds of the normaliser: ``normalizer`` (one store,
    the format every model had before mixtures) or ``store_normalizers`` (several)."""
    if isinstance(normalizer, StoreNormalizers):
        return {"store_normalizers": normalizer.to_dict()}
    return {"normalizer": normalizer.to_dict()}


def normalizer_from_extra(extra: dict) -> Normalizer | StoreNormalizers | None:
    """The inverse of :func:`normalizer_extra` (None when the directory has neither)."""
    if "store_normalizers" in extra:
        return StoreNormalizers.from_dict(extra["store_normalizers"])
    if "normalizer" in extra:
        return Normalizer.from_dict(extra["normalizer"])
    return None
