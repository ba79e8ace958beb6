"""Plots for a person to look at: a loss curve, and clips above their reconstructions (cv2 / matplotlib, imported when
used)."""

from __future__ import annotations

from pathlib import Path

import torch

from fvla_rl import keys


def save_recon_png(path: Path, clips: list[torch.Tensor], recons: list[torch.Tensor], max_clips: int = 3) -> None:
    """Rows: original / reconstruction per clip; columns: first, middle, last frame of each view."""
    import cv2
    import numpy as np

    rows = []
    for clip, rec in list(zip(clips, recons))[:max_clips]:
        t = clip.shape[1]
        times = sorted({0, t // 2, t - 1})
        for label, x in (("orig", clip[0]), ("recon", rec[0])):  # [T, V, 3, R, R]
            tiles = [x[i, v].permute(1, 2, 0).numpy() for v in range(x.shape[1]) for i in times]
            row = np.concatenate(
                [np.pad(tile, ((1, 1), (1, 1), (0, 0)), constant_values=255) for tile in tiles], axis=1
            )
            rows.append((label, row))
    scale = max(1, 128 // clips[0].shape[-1])
    margin = 56
    out = []
    for label, row in rows:
        row = cv2.resize(row, (row.shape[1] * scale, row.shape[0] * scale), interpolation=cv2.INTER_NEAREST)
        pad = np.full((row.shape[0], margin, 3), 255, np.uint8)
        cv2.putText(pad, label, (2, row.shape[0] // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        out.append(np.concatenate([pad, row], axis=1))
    t, r = clips[0].shape[1], clips[0].shape[-1] * scale + 2 * scale
    header = np.full((18, out[0].shape[1], 3), 255, np.uint8)
    times = sorted({0, t // 2, t - 1})
    for j, (view, i) in enumerate((v, i) for v in keys.VIEWS for i in times):
        cv2.putText(
            header,
            f"{view.split('_')[0]} t{i + 1}",
            (margin + j * r + 4, 13),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.4,
            (0, 0, 0),
            1,
            cv2.LINE_AA,
        )
    img = np.concatenate([header] + out, axis=0)
    cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))


def save_loss_png(path: Path, losses: list[float]) -> None:
    if not losses:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(range(1, len(losses) + 1), losses, lw=0.8, alpha=0.5, label="loss")
    k = max(1, len(losses) // 20)
    if k > 1:
        smooth = torch.tensor(losses).unfold(0, k, 1).mean(1).tolist()
        ax.plot(range(k, len(losses) + 1), smooth, lw=1.5, label=f"mean over {k} steps")
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("pixel MSE + KL term")
    ax.set_title("compact VAE fit")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
