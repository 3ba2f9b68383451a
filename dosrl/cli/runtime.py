"""The job's own top-level keys, checked at the door, and the job's threads.

``device``, ``threads``, ``seed``, ``checkpoint_name``, ``skip_existing`` and ``post_eval`` are
checked by :func:`check_top_level` on the composed config before Hydra makes a run directory
(:mod:`.command_line`) and again when a job starts (a config composed from Python). Each failure
is one :class:`~dosrl.errors.ConfigError` naming the key, the allowed values and the value given.

Threads (docs/configuration.md, "Threads"): every solver's work is batched tabular or simulation
work on small tensors, which one thread per job runs fastest on a shared machine. Beside one busy
core, torch's default of one thread per core ran Nash-Q 2x slower, and at low priority more than
10x slower (docs/results/threads.md). So ``threads: auto`` runs one torch thread, and one BLAS
thread, per job: a sweep of several jobs at once shares the cores between them.
"""

from __future__ import annotations

import warnings

from .. import checks
from ..errors import ConfigError

__all__ = ["TOP_LEVEL", "check_top_level", "check_value", "resolve_threads", "apply_threads", "check_device"]

TOP_LEVEL = ("device", "threads", "seed", "checkpoint_name", "skip_existing", "post_eval")
MAX_THREADS = 1024
SEED_MAX = 2**63 - 1  # torch.Generator.manual_seed takes a 64-bit seed
# the run directory's own files, which a checkpoint of that name would overwrite
RUN_FILES = ("summary.json", "eval.json", "policy.npz", "dosrl.log", "dosrl.evaluate.log", "network.png",
             "levels.png", "tb")
# post_eval: the eval.* keys it does not read (they belong to dosrl-evaluate), with their defaults
POST_EVAL_UNREAD = {"attacker": "policy", "out": None, "q_learning": None}


def check_device(value) -> str:
    """``cpu``, ``cuda`` or ``cuda:N``; CUDA refused where torch sees none (or fewer than ``N + 1``)."""
    text = str(value)
    if not isinstance(value, str) or not (text == "cpu" or text == "cuda" or
                                          (text.startswith("cuda:") and text[5:].isdigit())):
        raise ConfigError(f"device = {value!r} is not one of cpu, cuda, cuda:N")
    if text.startswith("cuda"):
        import torch  # only where CUDA is asked for: an exact solve never loads torch's CUDA state

        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        index = int(text[5:]) if ":" in text else 0
        if count == 0:
            raise ConfigError(f"device = {text!r} but no CUDA device is available here (torch "
                              f"{torch.__version__}, built {'with' if torch.version.cuda else 'without'} CUDA): "
                              "use device=cpu")
        if index >= count:
            raise ConfigError(f"device = {text!r} but this machine has {count} CUDA device(s): "
                              f"cuda:0 .. cuda:{count - 1}")
    return text


def _threads(value):
    if value is None or value == "auto":
        return value
    if isinstance(value, str) and not value.isdigit():
        raise ConfigError(f"threads = {value!r} must be auto, null (torch's default) or an integer in "
                          f"[1, {MAX_THREADS}]")
    return checks.integer("threads", value, 1, MAX_THREADS)


def _checkpoint_name(value) -> str:
    text = str(value) if isinstance(value, str) else None
    if not text or "/" in text or "\\" in text or text in (".", "..") or text.startswith("."):
        raise ConfigError(f"checkpoint_name = {value!r} must be a file name (no folder, not hidden), "
                          "e.g. policy.pt")
    if text in RUN_FILES:
        raise ConfigError(f"checkpoint_name = {text!r} would overwrite the run's own {text}: choose another name "
                          "(e.g. policy.pt)")
    return text


def _post_eval(value):
    if value is None:
        return None
    if not isinstance(value, dict):
        raise ConfigError(f"post_eval = {value!r} must be null or a mapping of eval.* keys, e.g. "
                          "'post_eval={T: 1000000}'")
    from ..montecarlo.common import check_budget, check_method  # Monte Carlo's own checks (torch: only here)

    check_budget(value.get("env", "scheduling"), value.get("T", 1_000_000), value.get("batch", 10_000),
                 value.get("burn_in"), key="post_eval")
    check_method(value.get("method") or "auto", value.get("tilt"), key="post_eval")
    checks.integer("post_eval.seed", value.get("seed", 0), 0, SEED_MAX)
    for key, default in POST_EVAL_UNREAD.items():
        if key in value and value[key] != default:
            raise ConfigError(f"post_eval.{key} = {value[key]!r}: post_eval scores the run's own pair into its run "
                              f"directory; eval.{key} is dosrl-evaluate's (dosrl-evaluate checkpoint=PATH "
                              f"eval.{key}=...)")
    return value


def _flag(name: str, value) -> bool:
    if not isinstance(value, bool):
        raise ConfigError(f"{name} = {value!r} must be true or false")
    return value


_CHECKS = {
    "device": check_device,
    "threads": _threads,
    "seed": lambda v: checks.integer("seed", v, 0, SEED_MAX),
    "checkpoint_name": _checkpoint_name,
    "skip_existing": lambda v: _flag("skip_existing", v),
    "post_eval": _post_eval,
}


def check_value(key: str, value):
    """One top-level key's value, checked (:data:`TOP_LEVEL`)."""
    return _CHECKS[key](value)


def check_top_level(cfg) -> dict:
    """The top-level keys of a composed config (those it has), each checked: their plain values."""
    from omegaconf import OmegaConf

    out = {}
    for key in TOP_LEVEL:
        if key in cfg:
            node = cfg[key]
            value = OmegaConf.to_container(node, resolve=True) if OmegaConf.is_config(node) else node
            out[key] = check_value(key, value)
    return out


def resolve_threads(threads, jobs: int = 1) -> int | None:
    """The torch (and BLAS) threads of one job: ``auto`` is one (module docstring); an integer is
    taken as it is, with a warning where ``jobs`` jobs at once would ask for more threads than the
    machine has cores; ``None`` leaves torch's default."""
    import os

    threads = _threads(threads)
    if threads is None:
        return None
    if threads == "auto":
        return 1
    cores = os.cpu_count() or 1
    if threads * max(jobs, 1) > cores:
        warnings.warn(f"threads = {threads} with {jobs} job(s) at once asks for {threads * jobs} threads on "
                      f"{cores} core(s): each job then runs slower than with threads=auto", stacklevel=2)
    return threads


def apply_threads(threads: int | None) -> None:
    """Set torch's intra-op threads and the BLAS libraries' (numpy, SciPy) to ``threads``."""
    if threads is None:
        return
    import torch
    from threadpoolctl import threadpool_limits

    torch.set_num_threads(threads)
    threadpool_limits(limits=threads)
