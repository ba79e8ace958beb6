"""Helpers shared by the data tests: small mounted filesystems, stores of synthetic episodes."""

from __future__ import annotations

import contextlib
import subprocess
import uuid
from pathlib import Path

import pytest


@contextlib.contextmanager
def _mounted_tmpfs(where: Path, size_kb: int):
    where.mkdir(parents=True, exist_ok=True)
    res = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size_kb}k", f"fvla-test-{uuid.uuid4().hex[:8]}", str(where)],
        capture_output=True,
        text=True,
    )
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({res.stderr.strip() or 'not permitted'})")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], capture_output=True)


@pytest.fixture
def small_fs(tmp_path):
    """``small_fs(size_kb)`` mounts a tmpfs of that size under tmp_path (skips where mounting is not permitted)."""
    with contextlib.ExitStack() as stack:
        yield lambda size_kb: stack.enter_context(_mounted_tmpfs(tmp_path / f"mnt{uuid.uuid4().hex[:6]}", size_kb))


def remount_read_only(where: Path) -> None:
    """Make a :func:`small_fs` mount read-only (no file on it may be open for writing)."""
    res = subprocess.run(["mount", "-o", "remount,ro", str(where)], capture_output=True, text=True)
    if res.returncode != 0:
        raise RuntimeError(f"remount,ro of {where} failed: {res.stderr.strip()}")
