"""A run directory: config, git revision, metrics, plots, the writer lock (layout in :mod:`fvla_rl.runs`)."""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import time
from pathlib import Path
from typing import Any

from fvla_rl.atomic import LockHeld, atomic_write_json, atomic_write_text, lock_file
from fvla_rl.machine import machine_info


class RunError(RuntimeError):
    """A run directory that cannot be used as asked (locked, another config, damaged)."""


def git_revision(cwd: str | os.PathLike | None = None) -> dict:
    """``{"commit": sha, "dirty": bool}`` of the checkout the code runs from (``None`` outside git)."""
    here = Path(cwd or Path(__file__).resolve().parent)
    try:
        sha = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=10
        ).stdout.strip()
        dirty = bool(
            subprocess.run(
                ["git", "status", "--porcelain", "--untracked-files=no"],
                cwd=here,
                capture_output=True,
                text=True,
                timeout=10,
            ).stdout.strip()
        )
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}
    return {"commit": sha or None, "dirty": dirty if sha else None}


def override_value(value: Any) -> str:
    """``value`` written as a Hydra command-line value: ``null``, ``true``, ``3e-05``, ``[a,b]``,
    ``{path: x, weight: 1}``."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, (list, tuple)):
        return "[" + ",".join(override_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k}: {override_value(v)}" for k, v in value.items()) + "}"
    if isinstance(value, str) and not re.fullmatch(r"[\w./:+-]+", value):
        return "'" + value.replace("\\", "\\\\").replace("'", "\\'") + "'"
    return str(value)


def config_change_message(path: Path, old: dict, new: dict, keys: list[str], defaults: dict | None = None) -> str:
    """One line: which ``keys`` of the run at ``path`` differ between its ``old`` config and the ``new`` one, and the
    two ways on: the old values on the command line (a key the old run did not have: its default), or a new run."""

    def shown(cfg: dict, k: str) -> str:
        return repr(cfg[k]) if k in cfg else "(not set)"

    diffs = ", ".join(f"{k} {shown(old, k)} -> {shown(new, k)}" for k in keys)
    restore = {
        k: old[k] if k in old else defaults[k]
        for k in keys
        if k in new and (k in old or (defaults is not None and k in defaults))
    }
    back = " ".join(shlex.quote(f"{k}={override_value(v)}") for k, v in restore.items())
    return (
        f"{path} was started with another config ({diffs}): to resume it, rerun with the old values"
        f"{f' ({back})' if back else ''}; to train with the new ones, start a new run with name=<new name>"
    )


class RunDir:
    """Open (create or resume) the run directory ``path`` for writing; one writer at a time.

    ``config`` is the resolved stage config (JSON-able). A new run writes it; a resumed run checks that the
    keys in ``resume_must_match`` (default: all but ``ignore_on_resume``) are unchanged, so ``steps=...`` (rl:
    ``iterations``) can be raised to continue training while a changed model or learning rate is refused.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        config: dict,
        ignore_on_resume: tuple[str, ...] = ("steps", "iterations", "progress", "logger"),
        defaults: dict | None = None,
    ):
        """``defaults``: the schema's default values; a key the old run did not have (a field added to the schema
        since) is no change when the new value is its default, so runs started by older code still resume."""
        self.path = Path(path)
        self.path.mkdir(parents=True, exist_ok=True)
        try:
            self._lock = lock_file(self.path / ".lock", note=f"pid {os.getpid()}\n")
        except LockHeld as held:
            raise RunError(
                f"the run directory {self.path} is being written by {held.holder or 'another process'}; "
                "wait for it or use another run name"
            ) from None
        cfg_path = self.path / "config.json"
        self.resumed = cfg_path.exists()
        if self.resumed:
            old = json.loads(cfg_path.read_text())
            # a field added to the schema after the run started, at its default (or an empty one), is no change
            changed = {
                k: (old.get(k), config.get(k))
                for k in set(old) | set(config)
                if k not in ignore_on_resume
                and old.get(k) != config.get(k)
                and not (
                    k not in old
                    and (
                        config.get(k) in (None, [], {})
                        or (defaults is not None and k in defaults and defaults[k] == config.get(k))
                    )
                )
            }
            if changed:
                self._lock.close()  # refused: the lock is not held past the error (an in-process caller may retry)
                raise RunError(config_change_message(self.path, old, config, sorted(changed), defaults))
            atomic_write_json(cfg_path, {**old, **{k: config[k] for k in ignore_on_resume if k in config}})
        else:
            atomic_write_json(cfg_path, config)
            atomic_write_json(self.path / "git.json", {**git_revision(), "started": time.strftime("%Y-%m-%dT%H:%M:%S")})
            atomic_write_json(self.path / "machine.json", machine_info())
        self.config = config
        self.checkpoints = self.path / "checkpoints"
        self._metrics = None

    # --- metrics
    @property
    def metrics_path(self) -> Path:
        return self.path / "metrics.jsonl"

    def truncate_metrics(self, step: int) -> None:
        """Keep the metrics of steps <= ``step`` (a resume from the checkpoint at ``step`` logs the rest again)."""
        if self._metrics is not None:  # the file is replaced: the next log() reopens the new one
            self._metrics.close()
            self._metrics = None
        if self.metrics_path.exists():
            keep = [
                line
                for line in self.metrics_path.read_text().splitlines()
                if line.strip() and json.loads(line).get("step", 0) <= step
            ]
            atomic_write_text(self.metrics_path, "".join(line + "\n" for line in keep))

    def log(self, metrics: dict[str, Any], step: int) -> None:
        """Append one line ``{"step": step, **metrics}`` (flushed: a kill loses at most the line being written)."""
        if self._metrics is None:
            self._metrics = open(self.metrics_path, "a")
        self._metrics.write(json.dumps({"step": int(step), **{k: _plain(v) for k, v in metrics.items()}}) + "\n")
        self._metrics.flush()

    def read_metrics(self) -> list[dict]:
        if not self.metrics_path.exists():
            return []
        rows = []
        for line in self.metrics_path.read_text().splitlines():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:  # the line a kill cut short
                continue
        return rows

    def write_json(self, name: str, obj: Any) -> Path:
        return atomic_write_json(self.path / name, obj)

    def close(self) -> None:
        if self._metrics is not None:
            self._metrics.close()
            self._metrics = None
        if not self._lock.closed:
            self._lock.close()  # releases the flock

    def __enter__(self) -> "RunDir":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _plain(v):
    if hasattr(v, "item") and getattr(v, "numel", lambda: 2)() == 1:
        return v.item()
    return v
