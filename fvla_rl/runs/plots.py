"""PNG curves of a run's metrics.jsonl: one figure per metric prefix (train/, val/, time/, ...), one panel per
metric."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

from fvla_rl.atomic import atomic_write


def plot_metrics(rows: list[dict], out_dir: str | Path, skip: tuple[str, ...] = ()) -> list[Path]:
    """Write ``<out_dir>/<prefix>.png`` for every metric prefix of ``rows`` (``{"step": s, name: value}``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    series: dict[str, dict[str, tuple[list, list]]] = defaultdict(dict)
    for row in rows:
        for name, value in row.items():
            if name == "step" or name in skip or not isinstance(value, (int, float)):
                continue
            prefix = name.split("/")[0] if "/" in name else "metrics"
            xs, ys = series[prefix].setdefault(name, ([], []))
            xs.append(row["step"])
            ys.append(value)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for prefix, curves in sorted(series.items()):
        names = sorted(curves)
        cols = min(3, len(names))
        rows = -(-len(names) // cols)
        fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 2.6 * rows), squeeze=False)
        for ax, name in zip(axes.flat, names):  # one panel per metric: losses, lr and gradient norm differ in scale
            xs, ys = curves[name]
            ax.plot(xs, ys, lw=1.2, marker="o" if len(xs) < 20 else None, ms=3)
            ax.set_title(name, fontsize=9)
            ax.set_xlabel("step", fontsize=8)
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.3)
        for ax in list(axes.flat)[len(names) :]:
            ax.axis("off")
        fig.tight_layout()
        path = atomic_write(out / f"{prefix}.png", lambda f: fig.savefig(f, format="png", dpi=100))
        plt.close(fig)
        written.append(path)
    return written
