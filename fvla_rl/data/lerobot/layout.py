"""LeRobot dataset layouts and metadata, per format version (``meta/info.json`` ``codebase_version``)::

    v2.0 / v2.1   meta/info.json, meta/episodes.jsonl, meta/tasks.jsonl
                  data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet       one per episode
                  videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4
    v3.0          meta/info.json, meta/tasks.parquet, meta/episodes/chunk-XXX/file-XXX.parquet
                  data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet              many episodes
                  videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4    many episodes

(the actual templates are read from ``info.json``'s ``data_path`` / ``video_path``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

SUPPORTED_VERSIONS = ("v2.0", "v2.1", "v3.0")
INFO = "meta/info.json"

V21_DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
V21_VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
V30_DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
V30_VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"


class LeRobotFormatError(ValueError):
    """A LeRobot dataset that is missing files, malformed, or not importable as asked."""


@dataclass
class Episode:
    index: int
    length: int
    tasks: list[str]
    # v3.0 only
    data_file: tuple[int, int] | None = None
    video: dict[str, tuple[int, int, float, float]] | None = None  # key -> (chunk, file, from_ts, to_ts)


@dataclass
class Dataset:
    root: Path
    name: str
    version: str
    info: dict
    fps: float
    tasks: dict[int, str]
    episodes: list[Episode]

    @property
    def features(self) -> dict:
        return self.info.get("features", {})

    @property
    def camera_keys(self) -> list[str]:
        return [k for k, ft in self.features.items() if ft.get("dtype") in ("video", "image")]

    def is_video(self, key: str) -> bool:
        return self.features[key].get("dtype") == "video"

    def video_fps(self, key: str) -> float:
        vinfo = self.features[key].get("info") or self.features[key].get("video_info") or {}
        return float(vinfo.get("video.fps", self.fps))

    def video_hints(self, key: str) -> dict:
        """Codec and (width, height) of a video feature as ``info.json`` states them (may be absent)."""
        ft = self.features[key]
        vinfo = ft.get("info") or ft.get("video_info") or {}
        size = None
        if vinfo.get("video.width") and vinfo.get("video.height"):
            size = (int(vinfo["video.width"]), int(vinfo["video.height"]))
        elif len(ft.get("shape") or []) == 3:
            names = list(ft.get("names") or ["height", "width", "channels"])
            if names[:2] == ["height", "width"]:
                size = (int(ft["shape"][1]), int(ft["shape"][0]))
        return {"codec": vinfo.get("video.codec"), "size": size}

    @property
    def v3(self) -> bool:
        return self.version.startswith("v3")

    def data_path(self, ep: Episode) -> Path:
        if self.v3:
            chunk, file = ep.data_file
            rel = self.info.get("data_path") or V30_DATA_PATH
            return self.root / rel.format(chunk_index=chunk, file_index=file)
        rel = self.info.get("data_path") or V21_DATA_PATH
        return self.root / rel.format(episode_chunk=ep.index // self.chunks_size, episode_index=ep.index)

    def video_path(self, ep: Episode, key: str) -> Path:
        if self.v3:
            chunk, file, _, _ = ep.video[key]
            rel = self.info.get("video_path") or V30_VIDEO_PATH
            return self.root / rel.format(video_key=key, chunk_index=chunk, file_index=file)
        rel = self.info.get("video_path") or V21_VIDEO_PATH
        return self.root / rel.format(episode_chunk=ep.index // self.chunks_size, video_key=key, episode_index=ep.index)

    @property
    def chunks_size(self) -> int:
        return int(self.info.get("chunks_size") or 1000)


def read_jsonl(path: Path) -> list[dict]:
    if not path.exists():
        raise LeRobotFormatError(f"missing metadata file {path}")
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if line.strip():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError as exc:
                raise LeRobotFormatError(f"{path}:{n} is not valid JSON ({exc})") from exc
    return rows


def read_parquet(path: Path, columns: list[str] | None = None):
    import pyarrow.parquet as pq

    if not path.exists():
        raise LeRobotFormatError(f"missing parquet file {path}")
    try:
        return pq.read_table(path, columns=columns)
    except Exception as exc:  # noqa: BLE001 - pyarrow raises several types
        raise LeRobotFormatError(f"cannot read parquet file {path} ({type(exc).__name__}: {exc})") from exc


def _v3_tasks(root: Path) -> dict[int, str]:
    """``meta/tasks.parquet``: a ``task_index`` column, the task string as the (pandas) index or a column."""
    path = root / "meta/tasks.parquet"
    table = read_parquet(path)
    names = table.column_names
    string_col = None
    pandas_meta = (table.schema.metadata or {}).get(b"pandas")
    if pandas_meta:
        for c in json.loads(pandas_meta).get("index_columns", []):
            if isinstance(c, str) and c in names:
                string_col = c
    if string_col is None:
        string_col = "task" if "task" in names else "__index_level_0__" if "__index_level_0__" in names else None
    if string_col is None or "task_index" not in names:
        raise LeRobotFormatError(
            f"{path} has columns {names}; expected `task_index` and the task string (`task` or the index)."
        )
    idx = table.column("task_index").to_pylist()
    txt = table.column(string_col).to_pylist()
    return {int(i): str(t) for i, t in zip(idx, txt)}


def load_dataset(root: Path, dataset_name: str | None) -> Dataset:
    root = Path(root).expanduser()
    info_path = root / INFO
    if not info_path.exists():
        hint = (
            "the directory does not exist"
            if not root.exists()
            else f"found: {sorted(p.name for p in root.iterdir())[:10]}"
        )
        raise LeRobotFormatError(
            f"{root} is not a LeRobot dataset: no {INFO} ({hint}). Point ROOT at the dataset's top directory "
            "(the one holding meta/, data/ and videos/)."
        )
    try:
        info = json.loads(info_path.read_text())
    except json.JSONDecodeError as exc:
        raise LeRobotFormatError(f"{info_path} is not valid JSON ({exc})") from exc
    version = str(info.get("codebase_version", "unknown"))
    if version not in SUPPORTED_VERSIONS:
        raise LeRobotFormatError(
            f"{info_path} has codebase_version {version!r}; supported: {', '.join(SUPPORTED_VERSIONS)}. "
            "Convert older datasets with LeRobot's conversion scripts (e.g. convert_dataset_v21_to_v30)."
        )
    if "fps" not in info:
        raise LeRobotFormatError(f"{info_path} has no `fps`")
    fps = float(info["fps"])
    name = dataset_name or root.resolve().name

    if version.startswith("v3"):
        tasks = _v3_tasks(root)
        files = sorted((root / "meta/episodes").glob("chunk-*/file-*.parquet"))
        if not files:
            raise LeRobotFormatError(f"missing episode metadata: no parquet file under {root / 'meta/episodes'}")
        rows: list[dict] = []
        for f in files:
            import pyarrow.parquet as pq

            cols = [c for c in pq.read_schema(f).names if not c.startswith("stats/")]
            rows.extend(read_parquet(f, cols).to_pylist())
        video_keys = [k for k, ft in info.get("features", {}).items() if ft.get("dtype") == "video"]
        episodes = []
        for r in rows:
            try:
                video = {
                    k: (
                        int(r[f"videos/{k}/chunk_index"]),
                        int(r[f"videos/{k}/file_index"]),
                        float(r[f"videos/{k}/from_timestamp"]),
                        float(r[f"videos/{k}/to_timestamp"]),
                    )
                    for k in video_keys
                }
                length = r.get("length")
                if length is None:
                    length = int(r["dataset_to_index"]) - int(r["dataset_from_index"])
                episodes.append(
                    Episode(
                        index=int(r["episode_index"]),
                        length=int(length),
                        tasks=list(r.get("tasks") or []),
                        data_file=(int(r["data/chunk_index"]), int(r["data/file_index"])),
                        video=video,
                    )
                )
            except KeyError as exc:
                raise LeRobotFormatError(
                    f"episode metadata under {root / 'meta/episodes'} lacks the column {exc.args[0]!r}"
                ) from exc
    else:
        tasks = {int(r["task_index"]): str(r["task"]) for r in read_jsonl(root / "meta/tasks.jsonl")}
        episodes = [
            Episode(index=int(r["episode_index"]), length=int(r["length"]), tasks=list(r.get("tasks") or []))
            for r in read_jsonl(root / "meta/episodes.jsonl")
        ]
    episodes.sort(key=lambda e: e.index)
    return Dataset(root, name, version, info, fps, tasks, episodes)
