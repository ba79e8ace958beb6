"""The auxiliary state targets of align's ``state_aux_weight``: privileged object positions of each window's current
frame, standardised, looked up in the store by the batch's ``episode`` and ``step``.

A window's row is its episode's first row plus its step, whichever source drew it (pixels, latent cache, teacher
cache), so the targets need no change to the samplers. Each field (e.g. ``cube``: the cube's xyz) is read through its
task's layout in the store (each field a pose, xyz first, as ``fvla_rl.envs.privileged`` writes it); a task without
the field gives NaN there, which the loss masks. Mean and standard deviation come from the training episodes' frames,
so the held-out ones do not shape them.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from fvla_rl import keys
from fvla_rl.data.store import EpisodeStore, StoreError


class StateTargets:
    """``attach(td)`` sets ``state_target`` ``[B, 3 * len(fields)]`` (standardised xyz of every field, NaN where a
    task has none) from ``td``'s ``episode`` and ``step``."""

    def __init__(self, store: EpisodeStore, fields: list[str], train_episodes: list[int]):
        layouts = store.privileged_layout()  # a StoreError naming the fix when the store records no state
        if not fields:
            raise ValueError("state_aux_fields is empty: name the privileged fields to predict, e.g. [cube]")
        known = sorted({f for layout in layouts.values() for f in layout})
        unknown = [f for f in fields if f not in known]
        if unknown:
            raise ValueError(f"state_aux_fields {unknown} are not in the store's privileged layout (fields: {known})")
        state = store.column(keys.PRIVILEGED_STATE).as_subclass(torch.Tensor).float()
        task_of_row = store.column(keys.TASK_ID).as_subclass(torch.Tensor).long()
        targets = torch.full((state.shape[0], 3 * len(fields)), float("nan"))
        for t, task in enumerate(store.meta.tasks):
            layout, rows = layouts.get(task, {}), task_of_row == t
            for i, name in enumerate(fields):
                if name in layout:  # a pose [start, stop): its xyz position first
                    start = layout[name][0]
                    targets[rows, 3 * i : 3 * i + 3] = state[rows][:, start : start + 3]
        self._start = store.episode_start_by_id()
        train = torch.zeros(state.shape[0], dtype=torch.bool)
        chosen = set(train_episodes)
        for e in store.meta.episodes:
            if e.id in chosen:
                train[e.start : e.start + e.length] = True
        fit = targets[train]
        if not torch.isfinite(fit).any(0).all():
            raise StoreError(f"no training frame of {store.path} records every one of the fields {fields}")
        self.mean = fit.nanmean(0)
        self.std = (fit - self.mean).pow(2).nanmean(0).sqrt().clamp(min=1e-4)
        self.targets = (targets - self.mean) / self.std
        self.dim = targets.shape[1]

    def attach(self, td: TensorDictBase) -> TensorDictBase:
        rows = self._start[td.get(keys.EPISODE).cpu()] + td.get(keys.STEP).cpu()
        td.set(keys.STATE_TARGET, self.targets[rows])  # a TensorDict with a device moves it there
        return td
