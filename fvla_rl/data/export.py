"""Export an episode of a store to mp4, both views side by side (third-person | wrist)."""

from __future__ import annotations

from pathlib import Path

from fvla_rl import keys
from fvla_rl.data.store import EpisodeStore, as_numpy_video


def export_episode_mp4(
    store: EpisodeStore, index: int, path: str | Path, fps: float | None = None, scale: int = 1
) -> Path:
    """Write episode ``index`` of ``store`` to ``path`` (mp4v codec); returns the path."""

    if not 0 <= index < len(store):
        raise IndexError(f"episode {index} does not exist: the store has {len(store)} episodes (0..{len(store) - 1}).")
    return write_mp4(
        as_numpy_video(store.episode(index)[keys.PIXELS]), path, fps or store.meta.control_freq or 20.0, scale
    )


def write_mp4(video, path: str | Path, fps: float = 20.0, scale: int = 1) -> Path:
    """``[L, R, W, 3]`` uint8 RGB frames -> an mp4v file at ``path`` (written beside it, then renamed)."""
    import os

    import cv2

    L, R, W, _ = video.shape
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.partial{path.suffix}")
    size = (W * scale, R * scale)
    writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
    if not writer.isOpened():
        raise RuntimeError(f"OpenCV cannot open a video writer for {path}")
    for frame in video:
        bgr = cv2.cvtColor(frame, cv2.COLOR_RGB2BGR)
        if scale != 1:
            bgr = cv2.resize(bgr, size, interpolation=cv2.INTER_NEAREST)
        writer.write(bgr)
    writer.release()
    os.replace(tmp, path)
    return path
