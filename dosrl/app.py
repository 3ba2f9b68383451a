"""The command-line layer: config -> system -> game -> solver -> policy -> summary.

Shared by ``python -m dosrl`` and ``python -m dosrl.evaluate``: building the model from a Hydra
config (or from overrides through Hydra's compose API), the summary written as JSON, the
console report, and the handling of bad input (one clear message, exit status 2, no
traceback, nothing half-written in the run directory).
"""

from __future__ import annotations

import functools
import importlib
import logging
import shutil
import sys
import warnings
from pathlib import Path

import numpy as np
from hydra.errors import CompactHydraException
from omegaconf import DictConfig, OmegaConf

from .errors import ConfigError
from .game import SchedulingGame, game_from_config
from .system import LinearSystem, system_from_config

log = logging.getLogger("dosrl")

CONF_DIR = Path(__file__).resolve().parent.parent / "conf"

# solver name -> "module:function"; each function is run(cfg, game, out_dir) -> (Solution, extra)
SOLVERS = {
    "exact": "dosrl.solvers.exact:run",
    "nash_q": "dosrl.solvers.nash_q:run",
    "minimax_dqn": "dosrl.solvers.minimax_dqn:run",
}


def build(cfg: DictConfig, warn: bool = True) -> tuple[LinearSystem, SchedulingGame]:
    """The system and the game of a resolved config (and the job's torch thread count)."""
    if cfg.get("threads"):
        import torch

        torch.set_num_threads(int(cfg.threads))
    system = system_from_config(cfg.system)
    game = game_from_config(cfg.game, system, warn=warn)
    return system, game


def compose(overrides: list[str] | None = None, config_name: str = "config") -> DictConfig:
    """The project's config with command-line style overrides, through Hydra's compose API."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    if GlobalHydra.instance().is_initialized():
        return hydra_compose(config_name=config_name, overrides=list(overrides or []))
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return hydra_compose(config_name=config_name, overrides=list(overrides or []))


def solver_function(name: str):
    if name not in SOLVERS:
        raise ConfigError(f"solver.name = {name!r} is not one of {sorted(SOLVERS)}")
    module, fn = SOLVERS[name].split(":")
    return getattr(importlib.import_module(module), fn)


def run_dir() -> Path:
    """The Hydra job's output directory (the working directory outside Hydra)."""
    try:
        from hydra.core.hydra_config import HydraConfig

        return Path(HydraConfig.get().runtime.output_dir)
    except (ValueError, ImportError):
        return Path.cwd()


def task_overrides() -> list[str]:
    """The command line's Hydra overrides of the running job (empty outside Hydra)."""
    try:
        from hydra.core.hydra_config import HydraConfig

        return list(HydraConfig.get().overrides.task)
    except (ValueError, ImportError):
        return []


def _in_multirun() -> bool:
    try:
        from hydra.core.hydra_config import HydraConfig
        from hydra.types import RunMode

        return HydraConfig.get().mode == RunMode.MULTIRUN
    except (ValueError, ImportError):
        return False


def _remove_if_only_hydra_files(path: Path) -> None:
    """After a refused input the run directory holds only what Hydra wrote: remove it."""
    if not path.is_dir():
        return
    own = [p for p in path.iterdir() if not (p.name == ".hydra" or p.suffix == ".log")]
    if not own:
        shutil.rmtree(path, ignore_errors=True)
        try:  # Hydra's dated parent folder, if this run was its only content
            path.parent.rmdir()
        except OSError:
            pass


class JobFailed(ConfigError, CompactHydraException):
    """A refused input inside a multirun job."""


def _format_warning(message, category, filename, lineno, line=None):
    return f"dosrl: warning: {message}\n"


def guarded(task):
    """Run a Hydra task; turn a :class:`ConfigError` into one message and exit status 2."""

    @functools.wraps(task)
    def wrapper(cfg):
        warnings.formatwarning = _format_warning
        try:
            return task(cfg)
        except ConfigError as exc:
            _remove_if_only_hydra_files(run_dir())
            if _in_multirun():
                # The launcher records this job as failed, runs the others, and the sweep
                # exits non-zero; Hydra prints a compact exception as its message alone.
                raise JobFailed(f"dosrl: error: {exc}") from None
            print(f"dosrl: error: {exc}", file=sys.stderr, flush=True)
            sys.exit(2)

    return wrapper


# --------------------------------------------------------------------------------------------
# Summaries and reports


def policy_summary(game: SchedulingGame, controller: np.ndarray, attacker: np.ndarray) -> dict:
    """Value, NashConv, thresholds and rates of a policy pair, all computed exactly."""
    from . import evaluate as ev

    if controller.ndim == 3:  # finite horizon: time-varying policies
        C = game.finite_state_cost(controller.shape[0])
        value = ev.finite_evaluate(game, controller, attacker, C)
        br_a = ev.finite_best_response(game, controller, "attacker", C)
        br_c = ev.finite_best_response(game, attacker, "controller", C)
        p_t, p_a = ev.finite_rates(game, controller, attacker)
        first_c, first_a = controller[0], attacker[0]
        stationary = None
    else:
        pe = ev.evaluate_pair(game, controller, attacker)
        nc = ev.nash_conv(game, controller, attacker)
        value, br_a, br_c = pe.value, nc["attacker_best_response"], nc["controller_best_response"]
        p_t, p_a, stationary = pe.p_transmit, pe.p_attack, pe.stationary
        first_c, first_a = controller, attacker
    return {
        "value": value,
        "nash_conv": br_a - br_c,
        "attacker_best_response": br_a,
        "controller_best_response": br_c,
        "p_transmit": p_t,
        "p_attack": p_a,
        "thresholds": {"controller": ev.thresholds(first_c), "attacker": ev.thresholds(first_a)},
        "stationary": stationary,
    }


def make_summary(cfg: DictConfig, system: LinearSystem, game: SchedulingGame, solver: str,
                 controller: np.ndarray, attacker: np.ndarray, solve_s: float, checkpoint: Path | None,
                 extra: dict | None = None) -> dict:
    ps = policy_summary(game, controller, attacker)
    finite = controller.ndim == 3
    summary = {
        "solver": solver,
        "objective": game.objective,
        "value": ps["value"],
        "policy": {
            "controller": controller[0].tolist() if finite else controller.tolist(),
            "attacker": attacker[0].tolist() if finite else attacker.tolist(),
        },
        "thresholds": ps["thresholds"],
        "p_transmit": ps["p_transmit"],
        "p_attack": ps["p_attack"],
        "nash_conv": ps["nash_conv"],
        "attacker_best_response": ps["attacker_best_response"],
        "controller_best_response": ps["controller_best_response"],
        "feedback_gain": system.feedback_gain.tolist(),
        "Pbar": system.Pbar.tolist(),
        "lqg_constant": system.lqg_constant,
        "closed_loop_cost": system.lqg_constant + ps["value"],
        "bounded": game.bounded,
        "condition20": {"threshold": game.condition20, "guaranteed_success": game.guaranteed_success},
        "N": game.N,
        "lam": float(game.success[-1, 0]) if game.success.shape == (2, 2) else None,
        "lam_a": float(game.success[-1, -1]) if game.success.shape == (2, 2) else None,
        "time_varying": finite,
        "solve_s": solve_s,
        "checkpoint": str(checkpoint) if checkpoint is not None else None,
        "seed": int(cfg.seed),
    }
    if finite:
        summary["lqg_constant"] = (extra or {}).get("lqg_constant", summary["lqg_constant"])
        summary["closed_loop_cost"] = summary["lqg_constant"] + ps["value"]
    summary.update(extra or {})
    summary["_stationary"] = ps["stationary"]
    return summary


def _fmt(v) -> str:
    return "-" if v is None else str(v)


def format_report(summary: dict, game: SchedulingGame) -> str:
    """A readable account of a solved (or learned) game for the console."""
    L = np.array(summary["feedback_gain"])
    Pbar = np.array(summary["Pbar"])
    lines = [
        f"dosrl — {summary['solver']} solution of G^N (N = {game.N}, objective = {game.objective})",
        f"  feedback gain L = -F     {np.array2string(L, precision=4)}",
        f"  Pbar (posterior)         {np.array2string(Pbar, precision=4).replace(chr(10), chr(10) + ' ' * 27)}",
        f"  condition (20)           {'holds' if game.bounded else 'FAILS: the untruncated game is unbounded'}"
        f" (guaranteed success {game.guaranteed_success:.4g} vs 1 - 1/rho(A)^2 = {game.condition20:.4g})",
        f"  value J~                 {summary['value']:.6g}",
    ]
    if "exact_value" in summary:
        lines.append(f"  exact value              {summary['exact_value']:.6g}")
    lines += [
        f"  closed-loop cost         {summary['closed_loop_cost']:.6g}  (tr(SQ) = {summary['lqg_constant']:.6g} + J~)",
        f"  NashConv                 {summary['nash_conv']:.3g}",
        f"  p_transmit, p_attack     {summary['p_transmit']:.4f}, {summary['p_attack']:.4f}",
        f"  thresholds (c, a)        {_fmt(summary['thresholds']['controller'])}, {_fmt(summary['thresholds']['attacker'])}",
        f"  solve time               {summary['solve_s'] * 1e3:.2f} ms",
    ]
    ctrl = np.array(summary["policy"]["controller"])
    att = np.array(summary["policy"]["attacker"])
    mu = summary.get("_stationary")
    shown = _states_that_matter(ctrl, att, mu)
    head = "  state  P(nu!=0)  P(a!=0)" + ("   P(state)" if mu is not None else "")
    lines += ["", head]
    for s in shown:
        row = f"  {s:5d}  {1 - ctrl[s, 0]:8.4f}  {1 - att[s, 0]:7.4f}"
        if mu is not None:
            row += f"   {mu[s]:9.3g}"
        lines.append(row)
    if shown[-1] < game.N - 1:
        lines.append(f"  ... states {shown[-1] + 1}..{game.N - 1} play as state {shown[-1]}" + (" (N-1 forced)" if game.force_last else ""))
    if summary.get("checkpoint"):
        lines += ["", f"  checkpoint: {summary['checkpoint']}"]
    return "\n".join(lines)


def _states_that_matter(ctrl: np.ndarray, att: np.ndarray, mu) -> list[int]:
    """States up to where both policies have stopped changing and the chain's mass is spent."""
    N = ctrl.shape[0]
    last = 0
    for p in (ctrl, att):
        changes = np.flatnonzero(np.any(np.abs(np.diff(p[: N - 1], axis=0)) > 1e-9, axis=1))
        if changes.size:
            last = max(last, int(changes[-1]) + 1)
    if mu is not None:
        tail = np.cumsum(mu[::-1])[::-1]
        covered = np.flatnonzero(tail > 1e-4)
        if covered.size:
            last = max(last, int(covered[-1]))
    last = min(max(last + 1, 3), N - 1, 40)
    return list(range(last + 1))


def write_outputs(out_dir: Path, summary: dict, name: str = "summary.json") -> Path:
    from .checkpoint import atomic_write_json

    data = {k: v for k, v in summary.items() if not k.startswith("_")}
    path = out_dir / name
    atomic_write_json(path, data)
    return path


def resolved_config(cfg: DictConfig) -> dict:
    return OmegaConf.to_container(cfg, resolve=True)


def config_hash(cfg: DictConfig) -> str:
    """A short fingerprint of what a run computes (its resolved config, Hydra's own keys aside)."""
    import hashlib
    import json

    data = {k: v for k, v in resolved_config(cfg).items() if k not in ("hydra", "skip_existing")}
    return hashlib.sha256(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()[:16]


def finished(out_dir: Path, fingerprint: str) -> bool:
    """Whether ``out_dir`` holds a complete run of the config with this fingerprint."""
    import json

    path = Path(out_dir) / "summary.json"
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return False
    return bool(data.get("complete")) and data.get("config_hash") == fingerprint
