"""Hydra around the library: composing ``conf/``, the job's run directory, and refusing bad
input with one message (exit status 2, no traceback, nothing this run made left behind)."""

from __future__ import annotations

import contextlib
import functools
import hashlib
import importlib.abc
import json
import logging
import shutil
import sys
import warnings
from pathlib import Path

from hydra.core.hydra_config import HydraConfig
from hydra.errors import CompactHydraException
from hydra.types import RunMode
from omegaconf import DictConfig, OmegaConf

from ..config import conf_dir, model_from_config
from ..errors import ConfigError
from ..game import SchedulingGame
from ..system import LinearSystem

__all__ = ["CONF_DIR", "compose", "build", "plain", "run_dir", "task_overrides", "resolved_config", "config_hash",
           "finished", "guarded", "JobFailed", "job_console", "job_log", "start_job", "concurrent_jobs", "Interrupted"]

CONF_DIR = conf_dir()


def plain(node) -> dict:
    """A config node as plain Python values (``None`` stays ``None``)."""
    if node is None:
        return {}
    return OmegaConf.to_container(node, resolve=True) if OmegaConf.is_config(node) else dict(node)


def build(cfg: DictConfig, warn: bool = True) -> tuple[LinearSystem, SchedulingGame]:
    """The system and the game of a composed config."""
    return model_from_config({"system": plain(cfg.system), "game": plain(cfg.game)}, warn=warn)


def concurrent_jobs() -> int:
    """How many jobs of this run may run at once: 1, or a multirun launcher's parallel jobs
    (joblib's ``n_jobs``, -1 meaning one per core; submitit's jobs each get their own machine)."""
    import os

    hc = _hydra()
    if hc is None or hc.mode != RunMode.MULTIRUN:
        return 1
    n = hc.launcher.get("n_jobs") if "n_jobs" in hc.launcher else None
    if n is None:
        return 1
    n = int(n)
    return (os.cpu_count() or 1) if n < 0 else max(n, 1)


def start_job(cfg: DictConfig) -> dict:
    """A job's first step: its top-level keys checked (:mod:`.runtime`), its threads set, and its
    resolved config written to the job's log (``dosrl.log``)."""
    from .runtime import apply_threads, check_top_level, resolve_threads

    top = check_top_level(cfg)
    apply_threads(resolve_threads(top.get("threads", "auto"), concurrent_jobs()))
    if _hydra() is not None:
        _LOG.info("resolved config:\n%s", OmegaConf.to_yaml({k: v for k, v in resolved_config(cfg).items()
                                                             if k != "hydra"}).rstrip())
    return top


def compose(overrides: list[str] | None = None, config_name: str = "config") -> DictConfig:
    """The project's config with command-line style overrides, through Hydra's compose API."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    if GlobalHydra.instance().is_initialized():
        return hydra_compose(config_name=config_name, overrides=list(overrides or []))
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return hydra_compose(config_name=config_name, overrides=list(overrides or []))


def _hydra():
    try:
        return HydraConfig.get()
    except ValueError:  # not inside a Hydra job
        return None


def run_dir() -> Path:
    """The Hydra job's output directory (the working directory outside Hydra)."""
    hc = _hydra()
    return Path(hc.runtime.output_dir) if hc is not None else Path.cwd()


def task_overrides() -> list[str]:
    """The command line's overrides of the running job (empty outside Hydra)."""
    hc = _hydra()
    return list(hc.overrides.task) if hc is not None else []


def resolved_config(cfg: DictConfig) -> dict:
    return OmegaConf.to_container(cfg, resolve=True)


def config_hash(cfg: DictConfig) -> str:
    """A short fingerprint of what a run computes (its resolved config, Hydra's own keys aside)."""
    data = {k: v for k, v in resolved_config(cfg).items() if k not in ("hydra", "skip_existing")}
    return hashlib.sha256(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()[:16]


def finished(out_dir: Path, fingerprint: str) -> bool:
    """Whether ``out_dir`` holds a complete run of the config with this fingerprint."""
    try:
        data = json.loads((Path(out_dir) / "summary.json").read_text())
    except (OSError, ValueError):
        return False
    return bool(data.get("complete")) and data.get("config_hash") == fingerprint


# --------------------------------------------------------------------------------------------
# Refusing bad input


class JobFailed(ConfigError, CompactHydraException):
    """A refused input inside a multirun job."""


def _remove_refused_run(path: Path) -> None:
    """Remove what Hydra wrote for a refused run (``.hydra/`` and the job's log) and the run
    directory if that leaves it empty. Its parent goes too only when it is the dated folder of
    Hydra's default ``outputs/DATE/TIME`` layout and is left empty: a folder the user named
    (``hydra.run.dir=results/x``) is never removed, nor is anything Hydra did not write."""
    hc = _hydra()
    if not path.is_dir() or hc is None:
        return
    if any(not (p.name == ".hydra" or (p.suffix == ".log" and p.is_file())) for p in path.iterdir()):
        return  # something else is there: not only this run's Hydra files
    shutil.rmtree(path / ".hydra", ignore_errors=True)
    for p in path.glob("*.log"):
        p.unlink(missing_ok=True)
    try:
        path.rmdir()
    except OSError:
        return
    user_dir = any(o.split("=", 1)[0].lstrip("+") == "hydra.run.dir" for o in hc.overrides.hydra)
    if hc.mode == RunMode.RUN and not user_dir:
        # Hydra's dated folder, if this run was its only content, and outputs/ above it likewise
        for folder in (path.parent, path.parent.parent):
            try:
                folder.rmdir()
            except OSError:
                return


def _format_warning(message, category, filename, lineno, line=None):
    return f"dosrl: warning: {message}\n"


# --------------------------------------------------------------------------------------------
# The job's log: conf/hydra/job_logging/dosrl.yaml sends INFO and above to the run's log file
# (dosrl.log) and only warnings to the console. What the job prints (the report) is copied
# into that file, and the libraries that print their INFO on their own handler instead of
# propagating it (torchrl's coloured stdout handler, tensordict's stderr one, both set up when
# the library is imported) are routed to the job's handlers.

_PRINTED = logging.getLogger("dosrl.console")
_PRINTED.propagate = False  # only to the job's log files, never back to the console
# the job's own lines (its config, progress, a failure's traceback): to the log file only, too
_LOG = logging.getLogger("dosrl.job")
_LOG.propagate = False
# logger -> the module that installs its own handler when imported
_OWN_HANDLERS = {"torchrl": "torchrl._utils", "tensordict": "tensordict.utils"}


def _to_job_handlers(name: str) -> None:
    logger = logging.getLogger(name)
    for h in list(logger.handlers):
        logger.removeHandler(h)
    logger.propagate = True


class _AfterImport(importlib.abc.MetaPathFinder):
    """Routes a library's logger to the job's handlers right after the library's own setup
    (imports are lazy: an exact solve never loads torchrl)."""

    def __init__(self, module: str, logger: str):
        self.module, self.logger = module, logger

    def find_spec(self, fullname, path=None, target=None):
        if fullname != self.module:
            return None
        sys.meta_path.remove(self)
        spec = next((s for f in sys.meta_path if hasattr(f, "find_spec")
                     for s in [f.find_spec(fullname, path, target)] if s is not None), None)
        if spec is not None and spec.loader is not None and hasattr(spec.loader, "exec_module"):
            exec_module = spec.loader.exec_module

            def exec_then_route(module):
                exec_module(module)
                _to_job_handlers(self.logger)

            spec.loader.exec_module = exec_then_route
        return spec


class _Tee:
    """The job's stdout: written through, each printed piece also logged to the job's log file."""

    def __init__(self, stream):
        self._stream, self._pending = stream, ""

    def write(self, text: str) -> int:
        n = self._stream.write(text)
        self._pending += text
        if self._pending.endswith("\n"):  # print() writes its text, then the newline
            _PRINTED.info(self._pending.rstrip("\n"))
            self._pending = ""
        return n

    def flush(self) -> None:
        self._stream.flush()

    def close(self) -> None:
        """Log a last piece printed without its newline (``print(..., end="")``)."""
        if self._pending:
            _PRINTED.info(self._pending)
            self._pending = ""

    def __getattr__(self, name):
        return getattr(self._stream, name)


@contextlib.contextmanager
def job_console():
    """Inside a Hydra job: what is printed goes to the console and to the job's log file
    (``dosrl.log``); library loggers with their own console handlers log there instead."""
    files = [h for h in logging.getLogger().handlers if isinstance(h, logging.FileHandler)]
    if not files:  # hydra/job_logging=disabled, or not a Hydra job
        yield
        return
    for name, module in _OWN_HANDLERS.items():
        if module in sys.modules:
            _to_job_handlers(name)
        elif not any(isinstance(f, _AfterImport) and f.module == module for f in sys.meta_path):
            sys.meta_path.insert(0, _AfterImport(module, name))
    saved, _PRINTED.handlers[:] = list(_PRINTED.handlers), files
    saved_log, _LOG.handlers[:] = list(_LOG.handlers), files
    _PRINTED.setLevel(logging.INFO)
    _LOG.setLevel(logging.INFO)
    out = sys.stdout
    sys.stdout = tee = _Tee(out)
    try:
        yield
    finally:
        tee.close()
        sys.stdout = out
        _PRINTED.handlers[:] = saved
        _LOG.handlers[:] = saved_log


def job_log() -> logging.Logger:
    """The logger of the job's own lines: the run's log file (``dosrl.log``) only."""
    return _LOG


class Interrupted(Exception):
    """A job stopped by SIGINT or SIGTERM after writing what it had: exits ``128 + signum``."""

    def __init__(self, signum: int):
        import signal

        super().__init__(f"stopped by {signal.Signals(signum).name}")
        self.signum = signum


def guarded(task):
    """Run a Hydra task; turn a :class:`ConfigError` into one message and exit status 2."""

    @functools.wraps(task)
    def wrapper(cfg):
        warnings.formatwarning = _format_warning
        try:
            with job_console():
                try:
                    return task(cfg)
                except ConfigError as exc:
                    _LOG.error("refused: %s", exc)
                    raise
                except Interrupted as exc:
                    _LOG.warning("%s: the checkpoint and summary.json (stopped: signal) hold the run so far", exc)
                    raise
                except Exception:
                    _LOG.exception("the job failed")  # the traceback into dosrl.log; Hydra prints it too
                    raise
        except Interrupted as exc:
            print(f"dosrl: {exc}; the run so far is in {run_dir()}", file=sys.stderr, flush=True)
            sys.exit(128 + exc.signum)
        except ConfigError as exc:
            _remove_refused_run(run_dir())
            hc = _hydra()
            if hc is not None and hc.mode == RunMode.MULTIRUN:
                # The launcher records this job as failed, runs the others, and the sweep
                # exits non-zero; Hydra prints a compact exception as its message alone.
                raise JobFailed(f"dosrl: error: {exc}") from None
            print(f"dosrl: error: {exc}", file=sys.stderr, flush=True)
            sys.exit(2)

    return wrapper
