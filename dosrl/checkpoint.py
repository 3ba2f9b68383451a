"""Policy checkpoints: what ``python -m dosrl`` saves and ``python -m dosrl.evaluate`` scores.

A checkpoint is a ``torch.save`` dict of data only (tensors and plain Python values, loaded
with ``torch.load(weights_only=True)``: nothing in it is executed) with ``format =
"dosrl-policy"`` and a format ``version``; the game's ``signature`` (``N`` and the action
counts: what a policy must fit) and ``fingerprint`` (everything that defines the game); the
policies as float64 tensors (``[N, k]``, or ``[K, N, k]`` for a finite horizon); ``value``, the
exact value of that pair under the game's objective, and ``learned_estimate``, the learner's
own estimate (None for the exact solver); the resolved config and command line; and whatever a
learner needs to resume (``state``, with its ``settings``). Files are written to a temporary
name and renamed, so an interrupted run never leaves a half-written checkpoint.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np
import torch

from .errors import ConfigError
from .game import fingerprint_diff

FORMAT = "dosrl-policy"
VERSION = 2  # 2: game fingerprint, exact value of the pair, learner settings; data-only payload

__all__ = ["save_checkpoint", "load_checkpoint", "check_signature", "check_fingerprint", "config_differences",
           "atomic_write_json", "atomic_write_npz", "CheckpointError", "FORMAT", "VERSION"]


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


def atomic_write_npz(path, **arrays) -> None:
    """``numpy.savez`` written atomically (a reader never sees half a file)."""
    _atomic(Path(path), lambda fh: np.savez(fh, **arrays))


def _json_default(o):
    if isinstance(o, np.generic):  # numpy scalars, np.bool_ included
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, torch.Tensor):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o)}")


def save_checkpoint(path, *, solver: str, signature: dict, fingerprint: dict, controller, attacker,
                    value: float | None, learned_estimate: float | None = None, objective: str = "average",
                    config: dict | None = None, state: dict | None = None,
                    overrides: list[str] | None = None) -> Path:
    path = Path(path)
    payload = {
        "format": FORMAT,
        "version": VERSION,
        "solver": solver,
        "signature": dict(signature),
        "fingerprint": dict(fingerprint),
        "objective": objective,
        "controller": torch.as_tensor(np.asarray(controller), dtype=torch.float64),
        "attacker": torch.as_tensor(np.asarray(attacker), dtype=torch.float64),
        "value": None if value is None else float(value),  # exact value of this pair
        "learned_estimate": None if learned_estimate is None else float(learned_estimate),
        "config": config,
        "overrides": list(overrides or []),  # the command line that made it (Hydra overrides)
        "state": state,
    }
    _atomic(path, lambda fh: torch.save(payload, fh))
    return path


def load_checkpoint(path) -> dict:
    """Load and sanity-check a checkpoint; raises :class:`CheckpointError` with a clear message.

    Only data is loaded (``weights_only=True``): a file that needs code to unpickle is refused.
    """
    path = Path(str(path))
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # truncated, corrupt, foreign, or holding code: not a checkpoint we load
        raise CheckpointError(f"checkpoint {path} is corrupt or not a dosrl checkpoint "
                              f"({type(exc).__name__})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CheckpointError(f"checkpoint {path} is not a dosrl policy checkpoint")
    if data.get("version") != VERSION:
        raise CheckpointError(f"checkpoint {path} has format version {data.get('version')}, this dosrl reads "
                              f"version {VERSION}: re-create it with this version")
    for key in ("signature", "fingerprint", "controller", "attacker", "solver"):
        if key not in data:
            raise CheckpointError(f"checkpoint {path} is corrupt: it has no '{key}'")
    for key in ("controller", "attacker"):
        if not isinstance(data[key], torch.Tensor) or data[key].dim() not in (2, 3):
            raise CheckpointError(f"checkpoint {path} is corrupt: '{key}' is not a policy table")
    return data


# The config key behind each field of a game's fingerprint or signature, so that a refusal names
# what to change (docs/configuration.md): one key, or the keys that set a derived field.
_KEY_OF = {"N": "game.N", "lam": "game.lam", "lam_a": "game.lam_a", "c_s": "game.c_s", "c_a": "game.c_a",
           "max_tx": "game.max_tx", "max_jam": "game.max_jam", "objective": "game.objective", "eta": "game.eta",
           "horizon": "game.horizon", "force_last": "game.force_last", "K": "the number of game.plants (K)"}
_SET_BY = {
    "success": "game.lam, game.lam_a, or game.success / the power game's keys",
    "cost_controller": "game.c_s, or game.cost_controller / game.tx_price",
    "cost_attacker": "game.c_a, or game.cost_attacker / game.jam_price",
    "state_cost": "system.* and game.N",
    "state_costs": "system.*, game.plants and game.N",
    "network": "the game group (game=network or not)",
    "n_states": "game.N and game.plants",
    "n_controller": "the controller's actions: game.success, game.tx_power, game.max_tx",
    "n_attacker": "the attacker's actions: game.success, game.jam_power, game.max_jam",
}
_SHORT = 60  # a value longer than this (a state-cost table) is not quoted in a refusal


def _quoted(value) -> str | None:
    text = json.dumps(value, default=_json_default)
    return text if len(text) <= _SHORT else None


def _field_difference(field: str, saved, here) -> str:
    """``game.lam_a = 0.4 in the checkpoint, 0.5 here``, or for a derived field the keys that set it."""
    name = _KEY_OF.get(field) or (f"{field} (set by {_SET_BY[field]})" if field in _SET_BY else field)
    a, b = _quoted(saved), _quoted(here)
    return f"{name} = {a} in the checkpoint, {b} here" if a is not None and b is not None else name


def _flat(node, prefix: str) -> dict:
    if isinstance(node, dict):
        out = {}
        for key, value in node.items():
            out.update(_flat(value, f"{prefix}.{key}"))
        return out
    return {prefix: node}


def config_differences(saved: dict | None, here: dict | None, sections=("system", "game")) -> list[str]:
    """``game.lam_a = 0.4 in the checkpoint, 0.5 here`` for every key of the model's sections
    (``system``, ``game``) whose value differs between two resolved configs."""
    if not isinstance(saved, dict) or not isinstance(here, dict):
        return []
    a = {k: v for s in sections for k, v in _flat(saved.get(s), s).items()}
    b = {k: v for s in sections for k, v in _flat(here.get(s), s).items()}
    out = []
    for key in sorted(set(a) | set(b)):
        if key not in a or key not in b or a[key] != b[key]:
            shown = [("absent" if key not in d else _quoted(d[key]) or "a long value") for d in (a, b)]
            out.append(f"{key} = {shown[0]} in the checkpoint, {shown[1]} here")
    return out


def check_fingerprint(data: dict, game, path="checkpoint", config: dict | None = None) -> None:
    """Refuse a checkpoint made for another game: any difference in the game's fingerprint
    (success matrix, action costs, state-cost table, N, objective, eta, horizon, force_last).
    The refusal names the config keys that differ, with both values: from the checkpoint's stored
    config against ``config`` (this run's, resolved) where given, else the fingerprint's fields."""
    saved = data.get("fingerprint")
    if not isinstance(saved, dict):
        raise CheckpointError(f"{path} holds no game fingerprint: it cannot be matched to a game")
    here = game.fingerprint()
    diff = fingerprint_diff(saved, here)
    if diff:
        parts = config_differences(data.get("config"), config) if config is not None else []
        parts = parts or [_field_difference(k, saved.get(k), here.get(k)) for k in diff]
        raise CheckpointError(f"{path} was made for another game: {'; '.join(parts)}")


def check_signature(data: dict, game, path="checkpoint") -> None:
    """Refuse a checkpoint whose policies do not fit ``game`` (different N or action sets)."""
    want, have = game.signature(), data["signature"]
    diff = [k for k in want if have.get(k) != want[k]]
    if diff:
        parts = "; ".join(_field_difference(k, have.get(k), want[k]) for k in diff)
        raise CheckpointError(f"{path} was made for another game, which its policies do not fit: {parts}")
