"""Export an episode of a store to mp4, both views side by side (third-person | wrist)."""

from __future__ import annotations

from pathlib import Path

from fvla_rl import keys
from fvla_rl.data.store import EpisodeStore, as_numpy_video


def export_episode_mp4(store: EpisodeStore, index: int, path: str | Path, fps: float | None = None,
                       scale: int = 1) -> Path:
    """Write episode ``index`` of ``store`` to ``path`` (mp4v codec); returns the path."""
    import cv2

    if not 0 <= index < len(store):
        raise IndexError(f"episode {index} does not exist: the store has {len(store)} episodes (0..{len(store) - 1}).")
    video = as_numpy_video(store.episode(index)[keys.PIXELS])
    L, R, W, _ = video.shape
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    size = (W * scale, R * scale)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps or store.meta.control_freq or 20.0, size)
    if not writer.isOpened():
        raise RuntimeError(f"OpenCV cannot open a video writer for {path}")
    for frame in video:
        bgr = cv2.cvtColor(frame, cv2.COLOR_RGB2BGR)
        if scale != 1:
            bgr = cv2.resize(bgr, size, interpolation=cv2.INTER_NEAREST)
        writer.write(bgr)
    writer.release()
    return path
