"""``python -m dosrl game=network``: a network of plants solved or learned, and what it writes.

Besides ``summary.json`` and the checkpoint, a network run writes ``policy.npz`` (the pair over
the product state space, shaped ``[N]*K + [actions]``, with the action bitmasks) and, for two
plants, ``network.png`` (which sensor is polled and which link is jammed over the
``(tau_1, tau_2)`` grid).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from omegaconf import DictConfig

from .. import checks
from ..checkpoint import atomic_write_npz, save_checkpoint
from ..network import NetworkGame
from ..solvers.exact import solve_network
from .hydra_config import plain, resolved_config, task_overrides
from .report import time_line

__all__ = ["run_network", "network_summary", "format_network_report", "POLICY_FILE"]

POLICY_FILE = "policy.npz"


def network_summary(cfg: DictConfig, game: NetworkGame, solver: str, x: np.ndarray, y: np.ndarray, solve_s: float,
                    checkpoint: Path, policy_file: Path, extra: dict | None = None) -> dict:
    """``summary.json`` of a network run: the pair judged exactly (value, NashConv through both
    best responses, per-link rates) and the plants' LQG constants."""
    nc = game.nash_conv(x, y)
    rates = game.link_rates(x, y)
    lqg = [float(p.lqg_constant) for p in game.plants]
    summary = {
        "solver": solver,
        "game": "network",
        "objective": game.objective,
        "value": nc["value"],
        "nash_conv": nc["nash_conv"],
        "attacker_best_response": nc["attacker_best_response"],
        "controller_best_response": nc["controller_best_response"],
        "p_transmit": rates["p_transmit"],
        "p_attack": rates["p_attack"],
        "state_shape": list(game.state_shape),
        "n_states": game.n_states,
        "K": game.K,
        "N": game.N,
        "max_tx": game.max_tx,
        "max_jam": game.max_jam,
        "controller_actions": game.controller_actions.tolist(),
        "attacker_actions": game.attacker_actions.tolist(),
        "lam": game.lam.tolist(),
        "lam_a": game.lam_a.tolist(),
        "c_s": game.c_s.tolist(),
        "c_a": game.c_a.tolist(),
        "lqg_constants": lqg,
        "lqg_constant": float(sum(lqg)),
        "closed_loop_cost": float(sum(lqg)) + nc["value"],
        "policy_file": str(policy_file),
        "checkpoint": str(checkpoint),
        "solve_s": solve_s,
        "seed": int(cfg.seed),
    }
    summary.update(extra or {})
    summary["_stationary"] = rates["stationary"]
    summary["_controller"], summary["_attacker"] = x, y  # for post_eval; "_" keys are not written
    return summary


def format_network_report(summary: dict, game: NetworkGame) -> str:
    links = ", ".join(f"{p:.4f}" for p in summary["p_transmit"])
    jams = ", ".join(f"{p:.4f}" for p in summary["p_attack"])
    lines = [
        f"dosrl — {summary['solver']} solution of a network of K = {game.K} plants (N = {game.N}: "
        f"{game.n_states:,} states, max_tx = {game.max_tx}, max_jam = {game.max_jam}, objective = {game.objective})",
        f"  value J~ (this pair)     {summary['value']:.6g}",
    ]
    if summary.get("exact_value") is not None:
        lines.append(f"  exact value (solver)     {summary['exact_value']:.6g}")
    lines += [
        f"  closed-loop cost         {summary['closed_loop_cost']:.6g}  (sum_k tr(S_k Q_k) = {summary['lqg_constant']:.6g} + J~)",
        f"  NashConv                 {summary['nash_conv']:.3g}",
        f"  p_transmit per link      {links}",
        f"  p_attack per link        {jams}",
        time_line(summary),
        f"  policy: {summary['policy_file']}",
        f"  checkpoint: {summary['checkpoint']}",
    ]
    return "\n".join(lines)


def run_network(cfg: DictConfig, game: NetworkGame, solver: str, out: Path, ckpt: Path) -> dict:
    """Solve (``solver=exact``) or learn a network game; write the checkpoint, ``policy.npz`` and,
    for K = 2, ``network.png``. Returns the summary (written by the caller)."""
    if solver == "exact":
        scfg = plain(cfg.solver)
        sol = solve_network(game, tol=checks.number("solver.tol", scfg.get("tol", 1e-11), 0.0, low_open=True),
                            max_iter=checks.integer("solver.max_iter", scfg.get("max_iter", 500)))
        extra = {"iterations": sol.iterations, "residual": sol.residual, "method": sol.extra["method"]}
        save_checkpoint(ckpt, solver=solver, signature=game.signature(), fingerprint=game.fingerprint(),
                        controller=sol.controller, attacker=sol.attacker, value=sol.value, objective=game.objective,
                        config=resolved_config(cfg), overrides=task_overrides())
    else:
        from .training import train

        sol, extra = train(cfg, game, out, solver)
    x, y = sol.controller, sol.attacker
    policy_file = out / POLICY_FILE
    atomic_write_npz(policy_file, controller=x.reshape(*game.state_shape, -1), attacker=y.reshape(*game.state_shape, -1),
                     controller_actions=game.controller_actions, attacker_actions=game.attacker_actions)
    summary = network_summary(cfg, game, solver, x, y, sol.solve_s, ckpt, policy_file, extra)
    if game.K == 2:
        from .figures import network_figure, save_figure

        fig = network_figure(x, y, game.transmits(), game.jams(), game.N, summary["_stationary"],
                             f"{solver}: network of 2 plants, N = {game.N}")
        summary["network_figure"] = str(save_figure(fig, out / "network.png"))
    return summary

