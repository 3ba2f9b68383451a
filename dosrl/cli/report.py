"""What a run reports: ``summary.json`` (every key a contract), the console reports of both
commands, and output files written atomically."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from omegaconf import DictConfig

from ..checkpoint import atomic_write_json
from ..evaluate import policy_summary
from ..game import SchedulingGame
from ..game_protocol import Game

__all__ = ["make_summary", "write_levels_figure", "format_report", "format_eval", "format_seconds", "time_line", "write_outputs"]


def format_seconds(s: float) -> str:
    """``0.84 ms``, ``1.73 s``, ``4 min 12 s``: the unit a reader expects for the size."""
    if s < 1.0:
        return f"{s * 1e3:.3g} ms"
    if s < 120.0:
        return f"{s:.3g} s"
    return f"{int(s // 60)} min {s % 60:.0f} s"


def _json(v):
    """A rate as ``summary.json`` holds it: a number (one plant) or a list (one per link)."""
    return v.tolist() if isinstance(v, np.ndarray) else v


def make_summary(cfg: DictConfig, game: Game, solver: str, controller: np.ndarray, attacker: np.ndarray,
                 solve_s: float, checkpoint: Path | None, extra: dict | None = None) -> dict:
    """``summary.json`` of any game: the pair judged exactly (:func:`dosrl.policy_summary`), the
    game's own keys (:meth:`Game.summary <dosrl.game_protocol.Game.summary>`), the closed loop's
    cost (the LQG constant plus the value; a finite horizon's constant is the solver's) and the run's."""
    ps = policy_summary(game, controller, attacker)
    own = game.summary(controller, attacker)
    lqg = (extra or {}).get("lqg_constant", own["lqg_constant"])  # a finite horizon's: time-varying S_k
    summary = {
        "solver": solver,
        "objective": game.objective,
        "value": ps["value"],
        "nash_conv": ps["nash_conv"],
        "attacker_best_response": ps["attacker_best_response"],
        "controller_best_response": ps["controller_best_response"],
        "p_transmit": _json(ps["p_transmit"]),
        "p_attack": _json(ps["p_attack"]),
        **own,
        "closed_loop_cost": lqg + ps["value"],
        "solve_s": solve_s,
        "checkpoint": str(checkpoint) if checkpoint is not None else None,
        "seed": int(cfg.seed),
    }
    summary.update(extra or {})
    summary["_stationary"] = ps["stationary"]
    return summary


def write_levels_figure(out: Path, solver: str, game: SchedulingGame, x: np.ndarray, y: np.ndarray,
                        summary: dict) -> None:
    """``levels.png`` (``summary["levels_figure"]``): the levels a multi-level equilibrium plays."""
    if max(game.n_controller, game.n_attacker) <= 2:
        return
    from .figures import levels_figure, save_figure

    x, y = (x[0], y[0]) if x.ndim == 3 else (x, y)
    summary["levels_figure"] = str(save_figure(
        levels_figure(x, y, game.powers, summary.get("_stationary"), f"{solver}: levels played, N = {game.N}"),
        Path(out) / "levels.png"))


def time_line(summary: dict) -> str:
    """The report's line of solve or training time (with the env steps and what stopped a learner)."""
    return (f"  {'train time ' if 'train_s' in summary else 'solve time '}              {format_seconds(summary['solve_s'])}"
            + (f"  ({summary['env_steps']:.3g} env steps, stopped by {summary['stopped']})" if "env_steps" in summary
               else ""))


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
        f"  value J~ (this pair)     {summary['value']:.6g}",
    ]
    if summary.get("exact_value") is not None:
        lines.append(f"  exact value (solver)     {summary['exact_value']:.6g}")
    if summary.get("learned_estimate") is not None:
        lines.append(f"  learner's own estimate   {summary['learned_estimate']:.6g}")
    lines += [
        f"  closed-loop cost         {summary['closed_loop_cost']:.6g}  (tr(SQ) = {summary['lqg_constant']:.6g} + J~)",
        f"  NashConv                 {summary['nash_conv']:.3g}",
        f"  p_transmit, p_attack     {summary['p_transmit']:.4f}, {summary['p_attack']:.4f}",
        *([f"  mean level (c, a)        {summary['mean_level_controller']:.4f}, {summary['mean_level_attacker']:.4f}"]
          if summary.get("mean_level_controller") is not None and game.success.shape != (2, 2) else []),
        f"  thresholds (c, a)        {_fmt(summary['thresholds']['controller'])}, {_fmt(summary['thresholds']['attacker'])}",
        time_line(summary),
    ]
    if game.success.shape != (2, 2):
        rows = np.array2string(game.success, precision=4, suppress_small=True).splitlines()
        lines.append("  success[i, j]            " + rows[0])
        lines += ["                           " + r for r in rows[1:]]
        if game.powers is not None:
            lines.append(f"  powers (tx; jam)         {list(game.powers[0])}; {list(game.powers[1])}")
    ctrl = np.array(summary["policy"]["controller"])
    att = np.array(summary["policy"]["attacker"])
    mu = summary.get("_stationary")
    shown = _states_that_matter(ctrl, att, mu)
    multi = game.success.shape != (2, 2)
    head = "  state  P(nu!=0)  P(a!=0)" + ("  level c  level a" if multi else "") + ("   P(state)" if mu is not None else "")
    lines += ["", head]
    for s in shown:
        row = f"  {s:5d}  {1 - ctrl[s, 0]:8.4f}  {1 - att[s, 0]:7.4f}"
        if multi:
            row += f"  {ctrl[s] @ np.arange(ctrl.shape[1]):7.3f}  {att[s] @ np.arange(att.shape[1]):7.3f}"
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
    data = {k: v for k, v in summary.items() if not k.startswith("_")}
    path = Path(out_dir) / name
    atomic_write_json(path, data)
    return path


def format_eval(r: dict) -> str:
    """The console report of ``python -m dosrl.evaluate``."""
    lines = [
        f"dosrl.evaluate — {r['policy']} on {r['env']} (N = {r['N']})",
        f"  Monte Carlo cost       {r['avg_cost']:.6g} +- {r['stderr']:.3g}  ({r['steps']} steps, {r['batch']} envs, "
        f"burn-in {r['burn_in']}, method {r['method']}" + (" chosen by auto" if r.get("requested_method") == "auto"
                                                           and r["method"] != "auto" else "") + ")",
        f"  predicted (exact)      {r['predicted_cost']:.6g}" + ("   [tr(SQ) + J~]" if r["env"] == "closed_loop" else "   [J~]"),
    ]
    if r.get("z_score") is not None:
        lines.append(f"  (MC - exact) / stderr  {r['z_score']:+.2f}")
    if r["env"] == "closed_loop" and r["predicted_cost_untruncated"] != r["predicted_cost"]:
        lines.append(f"  untruncated holding   {r['predicted_cost_untruncated']:.6g}  (the closed loop does not cap tau at N-1)"
                     + (f"; (MC - it) / stderr {r['z_score_untruncated']:+.2f}"
                        if r.get("z_score_untruncated") is not None else ""))
    lines += [
        f"  p_transmit, p_attack   {r['p_transmit']:.4f}, {r['p_attack']:.4f}",
        f"  NashConv               {'-' if r['nash_conv'] is None else format(r['nash_conv'], '.3g')}",
        f"  speed                  {r['steps_per_s']:.3g} env-steps/s ({format_seconds(r['seconds'])})",
    ]
    if r.get("tilt") is not None:
        lines.append(f"  importance sampling    tilt {r['tilt']:.3g}, {r['cycles']} cycles, effective sample size "
                     f"{r['ess']:.0f}" + (f", predicted stderr {r['predicted_stderr']:.3g}"
                                          if r.get("predicted_stderr") is not None else ""))
    if not r["reliable"]:
        if r.get("tilt") is not None:
            lines.append("  warning: the importance weights are too uneven (effective sample size < 1000) or the "
                         "tilt's variance is infinite; raise eval.T or leave eval.tilt null")
        else:
            lines.append(f"  warning: {100 * r['rare_state_share']:.1f}% of the value sits in rarely visited states; "
                         "raise eval.T or use eval.method=importance")
    return "\n".join(lines)
