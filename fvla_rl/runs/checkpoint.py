"""Training checkpoints with exact resume (layout in :mod:`fvla_rl.runs`).

A checkpoint is a directory ``checkpoints/step-XXXXXXXX/`` holding ``state.pt`` (step, optimizer, LR
scheduler, the global torch / numpy / python RNG states, the state of every named ``torch.Generator`` the
stage samples with, and stage extras such as the normaliser) and one model directory per trained model
(:mod:`fvla_rl.models.checkpoint` format). It is written under a ``.partial`` name and renamed when
complete; ``checkpoints/latest.json`` is then replaced atomically and is the commit point. A kill at any
instant leaves the previous checkpoint loadable; stale ``.partial`` directories are removed by the next writer.

Loading checks the checkpoint ``latest.json`` names before anything is restored: ``state.pt`` loads and every model
directory's weights file opens (safetensors reads its header and checks the file covers every tensor, so a
truncated file is caught). A damaged one (a disk that filled, a copy cut short) is skipped with one warning line
naming it, and the newest earlier checkpoint that loads is used; with none, the error names the path and what to do.

Exact resume: restoring the weights, optimizer, scheduler and every RNG / generator state at step k makes
steps k+1.. identical to an uninterrupted run (tests/runs/test_checkpoint.py checks equality of losses).
"""

from __future__ import annotations

import logging
import math
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from fvla_rl.atomic import atomic_write_json, fsync_dir
from fvla_rl.models.checkpoint import CONFIG
from fvla_rl.rng import rng_state, set_rng_state
from fvla_rl.runs.rundir import RunError

LATEST = "latest.json"
log = logging.getLogger(__name__)


class NonFiniteLossError(FloatingPointError):
    """A NaN or inf loss: the run stops and keeps its last good checkpoint.

    ``what`` says what happened, ``str()`` adds the generic advice; :func:`fvla_rl.config.run_stage`, which knows
    the command line, prints ``what`` with the command of a new run at a lower learning rate instead (rerunning the
    same command would resume into the same NaN, and the run directory refuses another ``lr``)."""

    ADVICE = (
        "Lower the learning rate in a new run (lr=<lower> name=<new name>: a run directory keeps the config it "
        "started with), or check the data (fvla store-summary)."
    )

    def __init__(self, what: str):
        super().__init__(what)
        self.what = what

    def __str__(self) -> str:
        return f"{self.what} {self.ADVICE}"


def check_finite(losses: dict[str, torch.Tensor | float], step: int, last_checkpoint: int | None = None) -> None:
    bad = {
        k: float(v)
        for k, v in ((k, v.detach() if hasattr(v, "detach") else v) for k, v in losses.items())
        if not math.isfinite(float(v))
    }
    if bad:
        kept = (
            f"the last good checkpoint (step {last_checkpoint}) is kept"
            if last_checkpoint
            else "no checkpoint was written yet"
        )
        raise NonFiniteLossError(f"non-finite loss at step {step}: {bad}; the run stopped and {kept}.")


def save_checkpoint(
    checkpoints: str | os.PathLike,
    step: int,
    models: dict[str, Any],
    optimizer=None,
    scheduler=None,
    generators: dict[str, torch.Generator] | None = None,
    extra: dict | None = None,
    keep: int = 2,
    optimizer_state: dict | None = None,
) -> Path:
    """Write the checkpoint of ``step``; ``models`` maps a name to a module with ``save_pretrained(dir)``.
    ``optimizer_state``: stored instead of ``optimizer.state_dict()`` (a sharded optimiser's gathered state)."""
    root = Path(checkpoints)
    root.mkdir(parents=True, exist_ok=True)
    for stale in root.glob("*.partial"):
        shutil.rmtree(stale, ignore_errors=True)
    name = f"step-{step:08d}"
    tmp = root / f"{name}.partial"
    tmp.mkdir()
    for model_name, model in models.items():
        model.save_pretrained(tmp / model_name)
    state = {
        "step": step,
        "rng": rng_state(),
        "generators": {k: g.get_state() for k, g in (generators or {}).items()},
        "optimizer": optimizer_state
        if optimizer_state is not None
        else optimizer.state_dict()
        if optimizer is not None
        else None,
        "scheduler": scheduler.state_dict() if scheduler is not None else None,
        "extra": extra or {},
    }
    with open(tmp / "state.pt", "wb") as f:
        torch.save(state, f)
        f.flush()
        os.fsync(f.fileno())
    final = root / name
    if final.exists():  # a rerun of the same step (e.g. after a crash right after the rename)
        shutil.rmtree(final)
    os.rename(tmp, final)
    fsync_dir(root)
    atomic_write_json(root / LATEST, {"step": step, "dir": name})
    done = sorted(p for p in root.glob("step-*") if p.is_dir() and not p.name.endswith(".partial"))
    # checkpoints past this step are what a resume from an earlier one (after a damaged checkpoint) left behind:
    # latest.json names this step now, and keeping them would let a damaged one outlive the good ones
    later = [p for p in done if (_step_of(p) or 0) > step]
    done = [p for p in done if p not in later]
    for old in later + (done[:-keep] if keep > 0 else []):
        shutil.rmtree(old, ignore_errors=True)
    return final


@dataclass
class Checkpoint:
    path: Path
    step: int
    state: dict

    def model_dir(self, name: str) -> Path:
        return self.path / name

    def restore(self, optimizer=None, scheduler=None, generators: dict[str, torch.Generator] | None = None) -> None:
        """Optimizer, scheduler, global RNGs and the named generators as they were at ``step``."""
        if optimizer is not None and self.state.get("optimizer") is not None:
            optimizer.load_state_dict(self.state["optimizer"])
        if scheduler is not None and self.state.get("scheduler") is not None:
            scheduler.load_state_dict(self.state["scheduler"])
        for k, g in (generators or {}).items():
            if k not in self.state["generators"]:
                raise KeyError(f"checkpoint {self.path} has no state for the generator {k!r}")
            g.set_state(self.state["generators"][k])
        set_rng_state(self.state["rng"])


class DamagedCheckpoint(Exception):
    """A checkpoint directory that does not read; the message names the file and why."""


def _step_of(path: Path) -> int | None:
    try:
        return int(path.name.removeprefix("step-"))
    except ValueError:
        return None


def _first_sentence(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    return f"{type(exc).__name__}: {text.split('. ')[0]}" if text else type(exc).__name__


def read_checkpoint(path: str | os.PathLike) -> Checkpoint:
    """The checkpoint in the directory ``path``, after checking that its ``state.pt`` loads and that every model
    directory in it has a ``config.json`` naming a weights file that opens; raises :class:`DamagedCheckpoint`."""
    import json

    from safetensors import safe_open

    path = Path(path)
    state_file = path / "state.pt"
    if not state_file.is_file():
        raise DamagedCheckpoint(f"{state_file} is missing")
    try:
        state = torch.load(state_file, map_location="cpu", weights_only=False)
        step = int(state["step"])
    except Exception as exc:  # truncated zip (RuntimeError), empty file (EOFError), garbage (UnpicklingError), ...
        raise DamagedCheckpoint(f"{state_file} does not load ({_first_sentence(exc)})") from None
    for model_dir in sorted(p for p in path.iterdir() if p.is_dir()):
        config = model_dir / CONFIG
        try:
            weights = model_dir / json.loads(config.read_text())["weights"]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise DamagedCheckpoint(f"{config} does not read ({_first_sentence(exc)})") from None
        try:
            with safe_open(str(weights), framework="pt") as f:
                f.keys()
        except Exception as exc:  # safetensors' SafetensorError: "incomplete metadata, file not fully covered"
            raise DamagedCheckpoint(f"{weights} does not open ({_first_sentence(exc)})") from None
    return Checkpoint(path, step, state)


def load_checkpoint(checkpoints: str | os.PathLike) -> Checkpoint | None:
    """The last complete checkpoint under ``checkpoints`` (None if there is none).

    The one ``latest.json`` names is checked (:func:`read_checkpoint`); if it is damaged, the newest earlier
    ``step-*`` directory that reads is returned instead, with one warning naming the damaged one. If none reads,
    :class:`~fvla_rl.runs.RunError` names the damaged path and says how to start over."""
    import json

    root = Path(checkpoints)
    latest = root / LATEST
    if not latest.exists():
        return None
    try:
        name = json.loads(latest.read_text())["dir"]
        path = root / name
        return read_checkpoint(path)
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        path, damage = latest, DamagedCheckpoint(f"{latest} does not parse ({_first_sentence(exc)})")
    except DamagedCheckpoint as exc:
        damage = exc
    newest = _step_of(path) if path != latest else None
    earlier = sorted(
        (
            p
            for p in root.glob("step-*")
            if p.is_dir() and _step_of(p) is not None and (newest is None or _step_of(p) < newest)
        ),
        key=_step_of,
        reverse=True,
    )
    skipped = []
    for candidate in earlier:
        try:
            ckpt = read_checkpoint(candidate)
        except DamagedCheckpoint as exc:
            skipped.append(str(exc))
            continue
        also = f" (also damaged: {'; '.join(skipped)})" if skipped else ""
        log.warning(
            f"checkpoint {path} is damaged: {damage}{also}; using the previous good checkpoint {candidate} "
            f"(step {ckpt.step})"
        )
        return ckpt
    run = root.parent if root.name == "checkpoints" else root
    also = (
        f"; the earlier ones are damaged too ({'; '.join(skipped)})" if skipped else "; no earlier checkpoint is left"
    )
    raise RunError(
        f"checkpoint {path} is damaged: {damage}{also}. Delete {run} to start this run over, or start a "
        "new run with name=<new name>"
    )
