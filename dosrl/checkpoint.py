"""Policy checkpoints: what ``python -m dosrl`` saves and ``python -m dosrl.evaluate`` scores.

A checkpoint is a ``torch.save`` dict with ``format = "dosrl-policy"``, the game's signature
(``N`` and the action counts), the policies as float64 tensors (``[N, k]``, or ``[K, N, k]``
for a finite horizon) and whatever the solver needs to resume (``state``). Files are written
to a temporary name and renamed, so an interrupted run never leaves a half-written checkpoint.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np
import torch

FORMAT = "dosrl-policy"
VERSION = 1

__all__ = ["save_checkpoint", "load_checkpoint", "check_signature", "atomic_write_json", "CheckpointError"]


from .errors import ConfigError


class CheckpointError(ConfigError):
    """A checkpoint that is missing, corrupt, or made for another game."""


def _atomic(path: Path, write) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the file ordinary permissions
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_json(path, data: dict) -> None:
    _atomic(Path(path), lambda fh: fh.write((json.dumps(data, indent=2, default=_json_default) + "\n").encode()))


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, torch.Tensor):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o)}")


def save_checkpoint(path, *, solver: str, signature: dict, controller, attacker, value: float | None = None,
                    objective: str = "average", config: dict | None = None, state: dict | None = None,
                    overrides: list[str] | None = None) -> Path:
    path = Path(path)
    payload = {
        "format": FORMAT,
        "version": VERSION,
        "solver": solver,
        "signature": dict(signature),
        "objective": objective,
        "controller": torch.as_tensor(np.asarray(controller), dtype=torch.float64),
        "attacker": torch.as_tensor(np.asarray(attacker), dtype=torch.float64),
        "value": value,
        "config": config,
        "overrides": list(overrides or []),  # the command line that made it (Hydra overrides)
        "state": state,
    }
    _atomic(path, lambda fh: torch.save(payload, fh))
    return path


def load_checkpoint(path) -> dict:
    """Load and sanity-check a checkpoint; raises :class:`CheckpointError` with a clear message."""
    path = Path(str(path))
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        data = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # any unpickling failure means the file is not a checkpoint
        raise CheckpointError(f"checkpoint {path} is corrupt or not a dosrl checkpoint ({type(exc).__name__})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CheckpointError(f"checkpoint {path} is not a dosrl policy checkpoint")
    for key in ("signature", "controller", "attacker"):
        if key not in data:
            raise CheckpointError(f"checkpoint {path} is corrupt: it has no '{key}'")
    return data


def check_signature(data: dict, game, path="checkpoint") -> None:
    """Refuse a checkpoint made for another game (different N or action sets)."""
    want, have = game.signature(), data["signature"]
    diff = [k for k in want if have.get(k) != want[k]]
    if diff:
        parts = ", ".join(f"{k} = {have.get(k)} (this game: {want[k]})" for k in diff)
        raise CheckpointError(f"{path} was made for another game: {parts}")
