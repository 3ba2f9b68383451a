"""``python -m dosrl game=network solver=adp``: the ADP planner's run (docs/adp.md).

Where the product space or the quotient fits, the pair's policy rows are judged exactly and
written as the exact solver's are (``summary.json``, ``policy.npz``, the checkpoint), with the
Odoni upper bound beside the exact NashConv. Beyond, ``summary.json`` holds the value estimate
and says which bounds are not available, and ``value_tables.npz`` the fitted tables, from which
:func:`dosrl.solvers.adp.policies_from_tables` rebuilds the lazy policies."""

from __future__ import annotations

import numpy as np
from omegaconf import DictConfig

from ..checkpoint import atomic_write_npz, save_checkpoint
from ..solvers.adp import odoni_upper_bound, settings_from_config, solve_adp
from .hydra_config import config_hash, finished, plain, resolved_config, run_dir, task_overrides
from .kinds import kind_of
from .report import make_summary, write_outputs

__all__ = ["run_adp"]


def run_adp(cfg: DictConfig, game) -> dict:
    """``solver=adp``: settings validated, and the game's kind and sizes checked by
    :func:`~dosrl.solvers.adp.solve_adp`, before anything is written."""
    settings = settings_from_config(plain(cfg.solver))
    out = run_dir()
    fingerprint = config_hash(cfg)
    if cfg.get("skip_existing") and finished(out, fingerprint):
        print(f"dosrl: {out} already holds this run's results (config {fingerprint}): skipped", flush=True)
        return {"skipped": True}
    res = solve_adp(game, settings)
    extra = {"method": "adp", "value_estimate": res.value_estimate, "iterations": res.iterations,
             "prices": res.prices, "adp_history": res.history[-1] if res.history else None}
    tables = out / "value_tables.npz"
    atomic_write_npz(tables, theta=res.h.theta, gid=res.h.gid, K=res.h.K, N=res.h.N, pairwise=res.h.pairwise)
    extra["value_tables"] = str(tables)
    if res.x is not None:
        target = res.exact_game
        h = res.h(target.taus())
        bound = odoni_upper_bound(target, res.x, res.y, h, h, sweeps=settings.odoni_sweeps)
        ckpt = out / str(cfg.get("checkpoint_name", "policy.pt"))
        save_checkpoint(ckpt, solver="adp", signature=target.signature(), fingerprint=target.fingerprint(),
                        controller=res.x, attacker=res.y, value=res.value_estimate, objective=target.objective,
                        config=resolved_config(cfg), overrides=task_overrides())
        summary = make_summary(cfg, target, "adp", res.x, res.y, res.solve_s, ckpt, extra)
        summary["nash_conv_pct"] = 100.0 * summary["nash_conv"] / abs(summary["value"]) if summary["value"] else None
        summary["nash_conv_upper"] = bound["nash_conv_upper"]
        summary["nash_conv_lower"] = summary["nash_conv"]  # exact: its own lower bound
        summary["bounds"] = ("nash_conv exact (both best responses); nash_conv_upper: Odoni's bound "
                             f"after {settings.odoni_sweeps} sweeps")
        kind = kind_of(target)
        kind.write_files(out, "adp", target, res.x, res.y, summary)
        report = kind.format_report(summary, target)
    else:
        summary = {"solver": "adp", "objective": game.objective, "value": res.value_estimate,
                   "nash_conv": None, "nash_conv_pct": None, "nash_conv_upper": None, "nash_conv_lower": None,
                   "bounds": ("not available at this size: exact NashConv and the Odoni bound need the product "
                              "space or the quotient enumerated; a lower bound needs the values of "
                              "dosrl.solvers.adp.adp_best_response's replies, estimated by Monte Carlo"),
                   "game": "network", "K": game.K, "N": game.N, "max_tx": game.max_tx, "max_jam": game.max_jam,
                   "link_groups": [list(g) for g in game.link_groups()], "solve_s": res.solve_s,
                   "seed": int(cfg.seed), "checkpoint": None, **extra}
        report = (f"dosrl — adp on a network of K = {game.K} plants (N = {game.N}, max_tx = {game.max_tx}, "
                  f"max_jam = {game.max_jam})\n  value estimate           {res.value_estimate:.6g}\n"
                  f"  NashConv                 not available at this size (see summary.json: bounds)\n"
                  f"  time                     {res.solve_s:.3g} s")
    summary["config_hash"] = fingerprint
    summary["complete"] = True
    write_outputs(out, _jsonable(summary))
    print(report, flush=True)
    print(f"  summary: {out / 'summary.json'}", flush=True)
    return {k: v for k, v in summary.items() if not k.startswith("_")}


def _jsonable(d):
    if isinstance(d, dict):
        return {k: (v if k.startswith("_") else _jsonable(v)) for k, v in d.items()}
    if isinstance(d, (list, tuple)):
        return [_jsonable(v) for v in d]
    if isinstance(d, np.generic):
        return d.item()
    return d
