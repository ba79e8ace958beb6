"""Training on several episode stores at once, mixed by weight (the paper pretrains on heterogeneous datasets,
e.g. ManiSkill demos plus an imported LeRobot dataset).

A training stage gives ``stores: [{path: A, weight: 0.7}, {path: B, weight: 0.3}]`` (or one ``store: PATH``):
:meth:`StoreMixture.open` opens each store, checks that they share the geometry one model needs (frame
resolution, number of views, action dim; :func:`check_compatible`), and splits each store's episodes with its
own :func:`~fvla_rl.data.clips.split_episodes`. :meth:`StoreMixture.clip_source` gives each store's clip
source (its latent cache of the one tokenizer, or pixels) and, for several stores, a :class:`MixtureSource`::

    per batch:  store of each of the B samples ~ Categorical(weights)      (torch.multinomial, the generator)
                n_i samples from store i's source, concatenated in store order, store_index [B] = i

Every draw (which store, which windows) comes from one ``torch.Generator``, so the mixture is reproducible
and a checkpoint of that generator's state (what the stages save as ``sampler``) resumes it exactly.
``store_index`` tells the loss which store's statistics normalise each sample
(:class:`fvla_rl.models.normalizer.StoreNormalizers`); ``task_id`` and ``episode`` stay the ids of the
sample's own store. One store is the plain source of :func:`~fvla_rl.data.latents.make_clip_source`
(no ``store_index``, the same draws and numbers as before mixtures existed).

Stores whose proprio dims differ are mixed without proprio (the batches carry none; a head that reads
proprio then needs stores with one proprio layout). Their control modes may differ: actions are
normalised per store, so each store's action units become [-1, 1] (quantile mode) on their own.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

import torch

from fvla_rl import keys
from fvla_rl.data.clips import split_episodes
from fvla_rl.data.latents import make_clip_source
from fvla_rl.data.store import EpisodeStore, StoreError

log = logging.getLogger(__name__)


@dataclass
class StoreSpec:
    """One store of a training mixture: its path and its (relative) sampling weight."""

    path: str = "data/store"
    weight: float = 1.0

    def __post_init__(self):
        if not (isinstance(self.weight, (int, float)) and math.isfinite(self.weight) and self.weight > 0):
            raise ValueError(
                f"the weight of store {self.path} must be a positive number, got {self.weight!r}: weights are "
                "relative sampling rates (0.7 and 0.3, or 7 and 3, mix the same way); "
                "drop a store instead of weighting it 0."
            )


def store_specs(store: str, stores: list) -> list[StoreSpec]:
    """The stores a training config names: ``stores`` (dicts or StoreSpecs) when given, else ``store`` alone."""
    specs = [s if isinstance(s, StoreSpec) else StoreSpec(**s) for s in stores] or [StoreSpec(store, 1.0)]
    paths = [str(Path(s.path).resolve()) for s in specs]
    dup = sorted({p for p in paths if paths.count(p) > 1})
    if dup:
        raise ValueError(f"stores lists {dup} more than once: give each store once, with the sum of its weights.")
    return specs


def geometry(store: EpisodeStore) -> dict:
    """What a mixture's stores must share: frame resolution, number of camera views, action dim."""
    schema = store.meta.row_schema
    return {
        "resolution": store.meta.resolution,
        "views": int(schema[keys.PIXELS][0][0]) if keys.PIXELS in schema else len(store.meta.views),
        "action_dim": int(schema[keys.ACTION][0][-1]) if keys.ACTION in schema else None,
    }


def check_compatible(stores: list[EpisodeStore]) -> None:
    """Refuse stores one model cannot train on together, saying what differs and what to do."""
    first = geometry(stores[0])
    fixes = {
        "resolution": "re-import or re-collect one of them at the other's resolution "
        "(`fvla import-lerobot ... --resolution R`, `fvla collect ... resolution=R`)",
        "views": "give every store two views (an import duplicates a single camera into both)",
        "action_dim": "mix only stores whose actions have the same dimension (the action head predicts one A)",
    }
    for s in stores[1:]:
        g = geometry(s)
        bad = [k for k in first if g[k] != first[k]]
        if bad:
            raise StoreError(
                f"the stores {stores[0].path} and {s.path} cannot be mixed: "
                + "; ".join(f"{k} {first[k]} vs {g[k]}" for k in bad)
                + ". To fix: "
                + "; ".join(fixes[k] for k in bad)
                + "."
            )


class MixtureSource:
    """Clip batches of ``batch_size`` samples drawn from ``sources`` by ``weights`` (see the module docstring).

    ``sources[i].sample(n)`` must give ``n`` samples of store ``i``. ``counts`` holds the samples drawn
    from each store since the source was built; :meth:`take_fractions` the realised mixture since its
    last call (what the stages log).
    """

    def __init__(
        self,
        sources: list,
        weights: list[float],
        batch_size: int,
        generator: torch.Generator | None,
        names: list[str],
        drop: tuple = (),
    ):
        if len(sources) != len(weights) or len(sources) != len(names):
            raise ValueError("MixtureSource needs one weight and one name per source")
        w = torch.as_tensor(weights, dtype=torch.float64)
        self.sources, self.names, self.batch_size, self.generator = sources, list(names), int(batch_size), generator
        self.probs = w / w.sum()
        self.drop = tuple(drop)  # keys the stores do not share (e.g. proprio of different dims)
        self.counts = torch.zeros(len(sources), dtype=torch.int64)
        self._window = torch.zeros(len(sources), dtype=torch.int64)

    def sample(self):
        which = torch.multinomial(self.probs, self.batch_size, replacement=True, generator=self.generator)
        n = torch.bincount(which, minlength=len(self.sources))
        self.counts += n
        self._window += n
        parts = []
        for i, (src, k) in enumerate(zip(self.sources, n.tolist())):
            if k:
                td = src.sample(k)
                td = td.exclude(*self.drop) if self.drop else td
                td.set(keys.STORE_INDEX, torch.full((k,), i, dtype=torch.int64))
                parts.append(td)
        return torch.cat(parts)

    def take_fractions(self, prefix: str = "train/mix_") -> dict[str, float]:
        """``{prefix + store name: fraction of the samples drawn since the last call}``."""
        total = int(self._window.sum())
        out = {f"{prefix}{name}": int(c) / total for name, c in zip(self.names, self._window.tolist())} if total else {}
        self._window.zero_()
        return out

    def __iter__(self):
        while True:
            yield self.sample()


class StoreMixture:
    """The stores of a training stage, their weights (summing to 1), names and train / held-out splits."""

    def __init__(self, stores: list[EpisodeStore], weights: list[float], holdout_fraction: float):
        check_compatible(stores)
        total = float(sum(weights))
        self.stores, self.weights = stores, [float(w) / total for w in weights]
        self.names = store_names(stores)
        self.splits = [split_episodes(s, holdout_fraction) for s in stores]
        self.unshared = self._unshared_keys()

    @classmethod
    def open(cls, specs: list[StoreSpec], holdout_fraction: float) -> "StoreMixture":
        return cls([EpisodeStore.open(s.path) for s in specs], [s.weight for s in specs], holdout_fraction)

    @property
    def is_mixture(self) -> bool:
        return len(self.stores) > 1

    def tasks(self, i: int) -> list[str]:
        return list(self.stores[i].meta.tasks)

    def clip_source(
        self,
        tokenizer,
        split: str,
        batch_size: int,
        horizon: int,
        frames: int | None,
        tokens: str,
        generator: torch.Generator | None,
        pixels: bool = False,
        tokenizer_dir: str | None = None,
        caches: list | None = None,
        stride: int | None = None,
    ):
        """Clip batches of the ``split`` ("train" or "held_out": the held-out episodes, or the training ones of a
        store that holds none out) of every store: :func:`~fvla_rl.data.latents.make_clip_source` per store,
        mixed by weight when there are several (one ``generator`` for every draw). ``caches``: per store, what to read
        instead of its latent cache (e.g. its teacher-embedding cache)."""
        if split not in ("train", "held_out"):
            raise ValueError(f"split must be 'train' or 'held_out', got {split!r}")
        sources = [
            make_clip_source(
                s,
                tokenizer,
                train if split == "train" else (held or train),
                batch_size,
                horizon,
                frames,
                tokens,
                generator,
                pixels,
                cache=None if caches is None else caches[i],
                tokenizer_dir=tokenizer_dir,
                stride=stride,
            )
            for i, (s, (train, held)) in enumerate(zip(self.stores, self.splits))
        ]
        if not self.is_mixture:
            return sources[0]
        return MixtureSource(sources, self.weights, batch_size, generator, self.names, self.unshared)

    def _unshared_keys(self) -> tuple:
        """Per-frame keys whose shapes differ between the stores (left out of mixture batches)."""
        shapes = {}
        for s in self.stores:
            schema = s.meta.row_schema
            shapes.setdefault(keys.PROPRIO, set()).add(
                tuple(schema[keys.PROPRIO][0]) if keys.PROPRIO in schema else None
            )
        out = tuple(k for k, v in shapes.items() if len(v) > 1)
        if out:
            log.warning("the stores' %s differ (%s): mixture batches carry none", out, shapes)
        return out

    def split_record(self) -> dict:
        """What a run's ``split.json`` holds: the train / held-out episode ids (per store for a mixture)."""
        if not self.is_mixture:
            train, held = self.splits[0]
            return {"train_episodes": train, "held_out_episodes": held}
        return {
            "stores": [
                {"name": n, "path": str(s.path), "weight": w, "train_episodes": tr, "held_out_episodes": he}
                for n, s, w, (tr, he) in zip(self.names, self.stores, self.weights, self.splits)
            ]
        }


def store_names(stores: list[EpisodeStore]) -> list[str]:
    """Each store's directory name, with its position appended where two names coincide."""
    names = [Path(s.path).name for s in stores]
    return [f"{n}{i}" if names.count(n) > 1 else n for i, n in enumerate(names)]
