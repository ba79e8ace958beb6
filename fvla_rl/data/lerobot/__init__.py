"""Import a local LeRobot-format dataset (v2.0/v2.1 or v3.0) into an fvla_rl episode store.

This is how LIBERO or Open X-Embodiment conversions published in the LeRobot format are brought
into fvla_rl. The dataset must already be on disk (nothing is downloaded).

Layouts: :mod:`fvla_rl.data.lerobot.layout`.

Per frame, ``observation.state`` becomes ``proprio``, ``action`` becomes ``action``, and two
camera features (``dtype`` ``"video"``: decoded from mp4 with OpenCV; ``dtype`` ``"image"``: PNG/JPEG
bytes inside the parquet) become the two views of ``pixels`` (view 0 third-person, view 1 wrist),
center-cropped to a square and resized to the store's resolution. ``next.done``/``next.reward``/
``next.success`` are used when present; otherwise a demonstration is taken as successful (reward 1
and success on its last frame) unless ``demo_success=False``.

Each imported episode is recorded with ``source=f"lerobot:{dataset_name}"`` and
``seed=episode_index`` (the LeRobot episode index); re-running the import into the same store skips
the (source, seed) pairs it already holds, so an interrupted import resumes where it stopped.

Command line::

    python -m fvla_rl.data.lerobot ROOT STORE [--views KEY0 KEY1] [--resolution R] [--max-episodes N]

Modules: :mod:`.layout` (dataset layouts and metadata per format version), :mod:`.video` (frame
decoding), :mod:`.importer` (episodes into a store, and the command line).
"""

from fvla_rl.data.lerobot.importer import build_parser, import_lerobot, main, source_tag, task_name
from fvla_rl.data.lerobot.layout import SUPPORTED_VERSIONS, LeRobotFormatError
from fvla_rl.data.lerobot.video import ffmpeg_exe, to_square

_ffmpeg_exe = ffmpeg_exe  # the name tests and scripts imported before the split

__all__ = [
    "LeRobotFormatError",
    "SUPPORTED_VERSIONS",
    "build_parser",
    "ffmpeg_exe",
    "import_lerobot",
    "main",
    "source_tag",
    "task_name",
    "to_square",
]
