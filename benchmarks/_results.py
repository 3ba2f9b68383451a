"""What every benchmark writes its JSON results with: :func:`write_json` stamps them (:func:`stamp`)
with the commit, the date, the machine's core count and the torch version, and writes atomically."""

from __future__ import annotations

import datetime
import os
import subprocess
from pathlib import Path

import torch

from dosrl.checkpoint import atomic_write_json

__all__ = ["REPO", "RESULTS", "stamp", "write_json", "merged_stamps"]

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results"  # the results the docs quote


def _commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return out.stdout.strip() if out.returncode == 0 and out.stdout.strip() else "unknown"


def stamp() -> dict:
    """``{"commit", "date", "nproc", "torch"}``: the checkout's ``git rev-parse HEAD`` (or
    ``"unknown"``; uncommitted changes are not recorded), the UTC time (ISO 8601),
    ``os.cpu_count()`` and ``torch.__version__``."""
    return {
        "commit": _commit(),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "nproc": os.cpu_count(),
        "torch": torch.__version__,
    }


def write_json(path, data: dict) -> None:
    """``data`` with ``"stamp"`` (:func:`stamp`) added, written atomically to ``path`` (its folder
    made as needed)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(path, {**data, "stamp": stamp()})


def merged_stamps(prior: dict) -> list:
    """The stamps of the runs an earlier results file ``prior`` was made of, for a run that keeps
    its rows (None: a run from before the stamps)."""
    return [*prior.get("merged_stamps", []), prior.get("stamp")]
