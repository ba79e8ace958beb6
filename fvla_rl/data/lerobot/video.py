"""Frame decoding: mp4 videos (OpenCV, with an ``ffmpeg`` executable for AV1) and images inside parquet."""

from __future__ import annotations

import functools
import shutil
import subprocess
from pathlib import Path

import numpy as np

from fvla_rl.data.lerobot.layout import Dataset, LeRobotFormatError

AV1_CODECS = ("av1", "av01", "libaom-av1", "libsvtav1", "libdav1d")
REENCODE_HINT = (
    "re-encode the videos to H.264 first, e.g. `ffmpeg -i in.mp4 -c:v libx264 -pix_fmt yuv420p out.mp4` "
    "(a static ffmpeg ships with `pip install imageio-ffmpeg`: "
    "`python -c 'import imageio_ffmpeg; print(imageio_ffmpeg.get_ffmpeg_exe())'`), or install ffmpeg "
    "so the importer can decode them itself"
)


def to_square(frame: np.ndarray, resolution: int) -> np.ndarray:
    """``[H, W, 3]`` -> ``[R, R, 3]``: center-crop to a square, then resize (INTER_AREA when shrinking)."""
    import cv2

    h, w = frame.shape[:2]
    if h != w:
        s = min(h, w)
        y, x = (h - s) // 2, (w - s) // 2
        frame = frame[y : y + s, x : x + s]
    s = frame.shape[0]
    if s != resolution:
        interp = cv2.INTER_AREA if s > resolution else cv2.INTER_LINEAR
        frame = cv2.resize(frame, (resolution, resolution), interpolation=interp)
    return np.ascontiguousarray(frame)


@functools.lru_cache(maxsize=1)
def ffmpeg_exe() -> str | None:
    """An ffmpeg executable: ``ffmpeg`` on PATH, else imageio-ffmpeg's static binary, else None."""
    exe = shutil.which("ffmpeg")
    if exe:
        return exe
    try:
        import imageio_ffmpeg

        return imageio_ffmpeg.get_ffmpeg_exe()
    except Exception:  # noqa: BLE001 - optional fallback
        return None


def _fourcc(cap) -> str:
    import cv2

    code = int(cap.get(cv2.CAP_PROP_FOURCC))
    return code.to_bytes(4, "little").decode("ascii", "replace").strip("\x00") or "?"


class VideoDecoder:
    """Decodes runs of frames from mp4 files, RGB ``[N, H, W, 3]`` uint8.

    OpenCV first: one capture per file stays open and is read forward, so the episodes of a v3.0
    file (concatenated in order) are decoded once without seeking. Files OpenCV's bundled FFmpeg
    cannot decode (AV1) go through an ``ffmpeg`` executable when one is available.
    """

    MAX_OPEN = 4

    def __init__(self) -> None:
        self._caps: dict[Path, list] = {}  # path -> [capture, next frame index]
        self._ffmpeg_only: dict[Path, tuple[int, int]] = {}  # path -> (width, height)

    def close(self) -> None:
        for cap, _ in self._caps.values():
            cap.release()
        self._caps.clear()

    def _open(self, path: Path):
        import cv2

        if not path.exists():
            raise LeRobotFormatError(f"missing video file {path}")
        cap = cv2.VideoCapture(str(path))
        if not cap.isOpened():
            raise LeRobotFormatError(f"OpenCV cannot open video file {path}")
        return cap

    def read(
        self,
        path: Path,
        start: int,
        count: int | None,
        fps: float,
        *,
        codec: str | None = None,
        size: tuple[int, int] | None = None,
    ) -> np.ndarray:
        """Frames ``start .. start+count-1`` (or to the end when ``count`` is None); may return fewer.

        ``codec``/``size`` (width, height) are hints from ``info.json``: AV1 files go straight to
        ffmpeg when one is available (OpenCV would only fail on them, noisily)."""
        import cv2

        if (
            path not in self._ffmpeg_only
            and codec
            and codec.lower() in AV1_CODECS
            and size
            and min(size) > 0
            and ffmpeg_exe() is not None
        ):
            if not path.exists():
                raise LeRobotFormatError(f"missing video file {path}")
            self._ffmpeg_only[path] = size
        if path in self._ffmpeg_only:
            return self._read_ffmpeg(path, start, count, fps)
        entry = self._caps.pop(path, None)
        if entry is not None and entry[1] > start:  # behind us: reopen and read forward again
            entry[0].release()
            entry = None
        while len(self._caps) >= self.MAX_OPEN:  # keep the most recently used captures
            old = next(iter(self._caps))
            self._caps.pop(old)[0].release()
        if entry is None:
            entry = [self._open(path), 0]
        self._caps[path] = entry
        cap = entry[0]
        if entry[1] == 0:
            ok, first = cap.read()
            if not ok:  # opens but decodes nothing: a codec this OpenCV build lacks (AV1)
                fourcc = _fourcc(cap)
                w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
                n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
                self._caps.pop(path)[0].release()
                if n <= 0:
                    return np.zeros((0, max(h, 1), max(w, 1), 3), np.uint8)
                if ffmpeg_exe() is None or w <= 0 or h <= 0:
                    raise LeRobotFormatError(
                        f"OpenCV {cv2.__version__} cannot decode {path} (codec {fourcc!r}; its bundled FFmpeg "
                        f"has no software AV1 decoder) and no ffmpeg executable was found: {REENCODE_HINT}."
                    )
                self._ffmpeg_only[path] = (w, h)
                return self._read_ffmpeg(path, start, count, fps)
            entry[1] = 1
            pending = [first] if start == 0 else []
        else:
            pending = []
        while entry[1] < start:  # skip forward (grab decodes without converting)
            if not cap.grab():
                return np.zeros((0, 1, 1, 3), np.uint8)
            entry[1] += 1
        frames = [cv2.cvtColor(f, cv2.COLOR_BGR2RGB) for f in pending]
        while count is None or len(frames) < count:
            ok, f = cap.read()
            if not ok:
                break
            entry[1] += 1
            frames.append(cv2.cvtColor(f, cv2.COLOR_BGR2RGB))
        if count is None:  # read to the end: this capture is spent
            self._caps.pop(path)[0].release()
        if not frames:
            return np.zeros((0, 1, 1, 3), np.uint8)
        return np.stack(frames)

    def _read_ffmpeg(self, path: Path, start: int, count: int | None, fps: float) -> np.ndarray:
        """Decode through ffmpeg. Any decode error is fatal: ffmpeg (libdav1d) reports a damaged AV1
        frame on stderr and goes on with exit status 0, so ``-xerror`` stops it there and any stderr
        at ``-loglevel error`` is an error too."""
        w, h = self._ffmpeg_only[path]
        cmd = [ffmpeg_exe(), "-hide_banner", "-loglevel", "error", "-nostdin", "-xerror"]
        if start > 0:  # half a frame early: frames with pts >= start/fps - 0.5/fps are kept
            cmd += ["-ss", f"{(start - 0.5) / fps:.6f}"]
        cmd += ["-i", str(path)]
        if count is not None:
            cmd += ["-frames:v", str(count)]
        cmd += ["-f", "rawvideo", "-pix_fmt", "rgb24", "-"]
        res = subprocess.run(cmd, capture_output=True, check=False)
        n = len(res.stdout) // (w * h * 3)
        err = res.stderr.decode(errors="replace").strip()
        if res.returncode != 0 or err:
            wanted = f"frames {start}..{start + count - 1}" if count is not None else f"frames {start}..end"
            raise LeRobotFormatError(
                f"{path} is damaged or cannot be decoded: ffmpeg stopped at frame {start + n} while decoding "
                f"{wanted} (exit status {res.returncode}): {err[-500:] or 'no message'}. Nothing of this "
                "episode was stored; replace the file (re-download or re-encode it) and rerun the import."
            )
        return np.frombuffer(res.stdout, np.uint8, count=n * w * h * 3).reshape(n, h, w, 3)


def decode_images(ds: Dataset, table, key: str, data_file: Path) -> np.ndarray:
    """A ``dtype: image`` column (structs ``{bytes, path}``) -> RGB ``[L, H, W, 3]``."""
    import cv2

    col = table.column(key).combine_chunks()
    out = []
    for i, cell in enumerate(col.to_pylist()):
        data = cell.get("bytes") if isinstance(cell, dict) else cell
        if data is None and isinstance(cell, dict) and cell.get("path"):
            p = Path(cell["path"])
            p = p if p.is_absolute() else ds.root / p
            if not p.exists():
                raise LeRobotFormatError(f"missing image file {p} (row {i} of {data_file}, column {key})")
            data = p.read_bytes()
        if data is None:
            raise LeRobotFormatError(f"row {i} of {data_file} has no image in column {key}")
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise LeRobotFormatError(f"cannot decode the image in row {i} of {data_file}, column {key}")
        out.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
    return np.stack(out)
