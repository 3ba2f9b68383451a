"""Model-based equilibria of G^N: the ground truth every learner is judged against.

* ``average`` — the paper's ``J~`` (eq. obja), the ``eta -> 1`` limit;
* ``discounted`` — any ``eta``, reporting the ``(1 - eta)``-normalised value from state 0;
* ``finite`` — horizon ``K`` by backward dynamic programming (Theorem 1) with the time-varying
  ``S_k``, ``M_k`` and the transient Kalman covariance.

The stationary objectives use strategy iteration on the Shapley operator: each iteration
evaluates a stationary pair exactly (one ``O(N)`` banded solve, see :mod:`dosrl.evaluate`) and
re-solves the stage games

    Q_s(i, j) = r(s, i, j) + eta (1 - p_ij) u_{n(s)}          (Shapley operator, eq. policy)

until the Shapley residual vanishes (Pollatschek-Avi-Itzhak, with Hoffman-Karp as the
safeguard: there the controller's reply is an MDP solved by Howard's policy iteration). Unlike relative value iteration this needs no
``1 / (1 - eta)`` sweeps and is insensitive to near-periodic chains.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from .. import matrix_game
from ..evaluate import chain_values, forced_mask, mdp_policy_iteration, objective_eta, _finite_q
from ..game import SchedulingGame

__all__ = ["Solution", "solve", "solve_stationary", "solve_finite", "stage_games"]


@dataclass
class Solution:
    """An equilibrium: policies ``[N, k]`` (``[K, N, k]`` for a finite horizon) and its value."""

    objective: str
    value: float
    controller: np.ndarray
    attacker: np.ndarray
    relative_values: np.ndarray | None = None
    iterations: int = 0
    residual: float = 0.0
    solve_s: float = 0.0
    extra: dict = field(default_factory=dict)


def stage_games(game: SchedulingGame, u: np.ndarray, eta: float, stage: np.ndarray | None = None) -> np.ndarray:
    """``Q[s, i, j] = r(s, i, j) + eta (1 - p_ij) u_{n(s)}`` (``u_0 = 0`` drops the arrival term)."""
    stage = game.stage_cost() if stage is None else stage
    return stage + eta * (1.0 - game.success)[None] * u[game.next_state][:, None, None]


def _solve_stage(game: SchedulingGame, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    val, x, y = matrix_game.solve(torch.from_numpy(Q))
    val, x, y = val.numpy().copy(), x.numpy().copy(), y.numpy().copy()
    if game.forced is not None:
        i, j = game.forced
        val[-1] = Q[-1, i, j]
        x[-1], y[-1] = np.eye(game.n_controller)[i], np.eye(game.n_attacker)[j]
    return val, x, y


def solve_stationary(game: SchedulingGame, eta: float | None = None, tol: float = 1e-11, max_iter: int = 500) -> Solution:
    """Stationary equilibrium for ``eta = 1`` (average cost) or ``eta < 1`` (discounted).

    Newton-like Pollatschek-Avi-Itzhak steps first (evaluate the stage games' equilibrium pair
    exactly, re-solve the stage games); they converge quadratically on these games but can
    cycle in general, so a stalled residual switches to Hoffman-Karp, which cannot.
    """
    eta = objective_eta(game) if eta is None else float(eta)
    t0 = time.perf_counter()
    stage = game.stage_cost()
    p = game.success
    mask_c = forced_mask(game, "controller")
    _, x, y = _solve_stage(game, stage)  # myopic start (u = 0)
    a_c = None
    method, best, stalls = "pai", np.inf, 0
    residual = np.inf
    for it in range(1, max_iter + 1):
        if method == "pai":
            r = np.einsum("si,sij,sj->s", x, stage, y)
            W, u = chain_values(r, np.einsum("si,ij,sj->s", x, p, y), eta)
        else:  # Hoffman-Karp: the controller best-responds exactly to the attacker's y
            cost_c = np.einsum("sij,sj->si", stage, y)
            W, u, a_c = mdp_policy_iteration(cost_c, y @ p.T, eta=eta, maximise=False, mask=mask_c, init=a_c)
        val, x, y = _solve_stage(game, stage_games(game, u, eta, stage))
        residual = float(np.max(np.abs(val - (u + W)) / (np.abs(u) + abs(W) + 1.0)))
        if residual <= tol:
            break
        if method == "pai":
            best, stalls = (residual, 0) if residual < 0.5 * best else (best, stalls + 1)
            if stalls >= 5:
                method = "hoffman-karp"
    else:
        raise RuntimeError(f"strategy iteration did not reach residual {tol} in {max_iter} iterations ({residual:.3g})")
    # The stage games' equilibrium at the fixed point, evaluated exactly.
    r = np.einsum("si,sij,sj->s", x, stage, y)
    value, u = chain_values(r, np.einsum("si,ij,sj->s", x, p, y), eta)
    return Solution(
        objective="average" if eta == 1.0 else "discounted",
        value=value,
        controller=x,
        attacker=y,
        relative_values=u,
        iterations=it,
        residual=residual,
        solve_s=time.perf_counter() - t0,
        extra={"method": method},
    )


def solve_finite(game: SchedulingGame, horizon: int | None = None) -> Solution:
    """Backward dynamic programming over ``k = K-1..0`` (Theorem 1).

    The value reported is the per-step scheduling cost ``V_0(0) / K`` from ``tau_{-1} = 0``; the
    policies are time-varying, ``[K, N, k]``. ``extra`` holds the LQG constant
    ``sum_k tr(S_{k+1} Q) / K`` and the state-cost table used.
    """
    from ..system import finite_horizon_riccati

    K = int(horizon if horizon is not None else game.horizon)
    t0 = time.perf_counter()
    C = game.finite_state_cost(K)
    N, m, n = game.N, game.n_controller, game.n_attacker
    xs, ys = np.empty((K, N, m)), np.empty((K, N, n))
    V = np.zeros(N)
    for k in range(K - 1, -1, -1):
        Q = _finite_q(game, C[k], V)
        V, xs[k], ys[k] = _solve_stage(game, Q)
    S, _, _ = finite_horizon_riccati(game.system, K)
    lqg = float(np.einsum("kab,ba->", S[1:], game.system.Q)) / K
    return Solution(
        objective="finite",
        value=float(V[0] / K),
        controller=xs,
        attacker=ys,
        iterations=K,
        solve_s=time.perf_counter() - t0,
        extra={"lqg_constant": lqg, "state_cost": C},
    )


def solve(game: SchedulingGame) -> Solution:
    """Solve ``game`` under its own objective."""
    if game.objective == "finite":
        return solve_finite(game)
    return solve_stationary(game)


def run(cfg, game: SchedulingGame, out_dir) -> tuple[Solution, dict]:
    """``solver=exact`` for ``python -m dosrl``."""
    scfg = cfg.solver
    if game.objective == "finite":
        sol = solve_finite(game)
        extra = {"lqg_constant": sol.extra["lqg_constant"], "horizon": game.horizon}
    else:
        sol = solve_stationary(game, tol=float(scfg.get("tol", 1e-11)), max_iter=int(scfg.get("max_iter", 500)))
        extra = {"iterations": sol.iterations, "residual": sol.residual, "method": sol.extra["method"]}
    return sol, extra
