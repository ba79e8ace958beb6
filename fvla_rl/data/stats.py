"""Per-store statistics for the normaliser (:class:`fvla_rl.models.normalizer.Normalizer`).

``store_statistics(store)`` reads the committed action and proprio columns and returns the keyword
arguments of ``Normalizer.from_stats``: the action's q01/q99 (quantile mode) or mean/std (mean_std mode),
the proprio mean/std, and the ``RobotDatasetMetadata`` fields the store knows (dataset id, control
frequency, camera keys, action space). Quantiles need the whole column (the store's running sums give
mean/std only); an action column of 10^6 frames x 7 floats is 28 MB, read once per stage.
"""

from __future__ import annotations

import torch

from fvla_rl import keys

ACTION_SPACE = {
    "pd_ee_delta_pose": "eef_delta",
    "pd_ee_delta_pos": "eef_delta",
    "pd_joint_pos": "joint_position",
    "pd_joint_delta_pos": "joint_delta",
}


def store_statistics(store, mode: str = "quantile", quantiles: tuple[float, float] = (0.01, 0.99)) -> dict:
    """Keyword arguments of ``Normalizer.from_stats`` for ``store`` (an :class:`~fvla_rl.data.store.EpisodeStore`)."""
    n = store.num_frames
    if not n:
        raise ValueError(
            f"the store at {store.path} has no frames: collect or import episodes before computing statistics"
        )
    actions = store.column(keys.ACTION).double()
    if mode == "quantile":
        # torch.quantile refuses > 16M elements; the column is small enough to sort per dimension
        lo, hi = (torch.from_numpy(_np_quantile(actions, q)) for q in quantiles)
        action = {"low": lo.float().tolist(), "high": hi.float().tolist()}
    elif mode == "mean_std":
        action = {"mean": actions.mean(0).float().tolist(), "std": actions.std(0).float().tolist()}
    else:
        raise ValueError(f"normalisation mode must be 'quantile' or 'mean_std', got {mode!r}")
    out = {
        "mode": mode,
        "action": action,
        "dataset_id": str(store.path.name),
        "control_frequency_hz": store.meta.control_freq,
        "camera_keys": tuple(keys.VIEWS),
        "action_space": ACTION_SPACE.get(store.meta.control_mode, "unknown"),
    }
    if keys.PROPRIO in store.meta.row_schema:
        proprio = store.column(keys.PROPRIO).double()
        out["proprio"] = {"mean": proprio.mean(0).float().tolist(), "std": proprio.std(0).float().tolist()}
    return out


def _np_quantile(x: torch.Tensor, q: float):
    import numpy as np

    return np.quantile(x.numpy(), q, axis=0)
