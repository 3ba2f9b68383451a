"""Model-based equilibria of G^N: the ground truth every learner is judged against.

* ``average`` — the paper's ``J~`` (eq. obja), the ``eta -> 1`` limit;
* ``discounted`` — any ``eta``, reporting the ``(1 - eta)``-normalised value from state 0;
* ``finite`` — horizon ``K`` by backward dynamic programming (Theorem 1) with the time-varying
  ``S_k``, ``M_k`` and the transient Kalman covariance.

The stationary objectives use strategy iteration on the Shapley operator
(:func:`dosrl.stochastic_game.strategy_iteration`, the loop every exact solve shares): each
iteration evaluates a stationary pair exactly (one ``O(N)`` banded solve, see
:mod:`dosrl.evaluate`) and re-solves the stage games of the Shapley operator (eq. policy,
:meth:`~dosrl.game.SchedulingGame.shapley`)

    Q_s(i, j) = r(s, i, j) + eta (1 - p_ij) u_{n(s)}

until the Shapley residual vanishes (Pollatschek-Avi-Itzhak, with Hoffman-Karp as the
safeguard: there the controller's reply is an MDP solved by Howard's policy iteration). Unlike
relative value iteration this needs no ``1 / (1 - eta)`` sweeps and is insensitive to
near-periodic chains.

:func:`solve_tabular` solves any :class:`~dosrl.stochastic_game.TabularGame` the same way, with
sparse evaluations: an estimated game (``solver=model_based``) or one without the holding-time
chain's structure.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from .. import matrix_game, stochastic_game
from ..evaluate import chain_values, mdp_policy_iteration, objective_eta
from ..game import SchedulingGame
from ..network import NetworkGame
from ..network_quotient import QuotientNetworkGame, quotient
from ..stochastic_game import DIRECT_MAX_STATES, TabularGame, strategy_iteration
from ..system import finite_horizon_riccati

__all__ = ["Solution", "solve", "solve_stationary", "solve_finite", "solve_tabular", "solve_network"]


@dataclass(repr=False)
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

    def __repr__(self) -> str:
        shape = "x".join(str(d) for d in self.controller.shape[:-1])
        return (f"Solution({self.objective}, value = {self.value:.6g}, policies over {shape} "
                f"{'(step, state)' if self.controller.ndim == 3 else 'states'}, iterations = {self.iterations}, "
                f"solve_s = {self.solve_s:.3g})")


def _solve_stage(game: SchedulingGame, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The stage games of every state in numpy, forced pair at ``N - 1`` (eq. prob_Q)."""
    val, x, y = matrix_game.solve_stage(torch.from_numpy(Q), game.forced)
    return val.numpy(), x.numpy(), y.numpy()


def solve_stationary(game: SchedulingGame, eta: float | None = None, tol: float = 1e-11,
                     max_iter: int = 500) -> Solution:
    """Stationary equilibrium for ``eta = 1`` (average cost) or ``eta < 1`` (discounted).

    Newton-like Pollatschek-Avi-Itzhak steps first (evaluate the stage games' equilibrium pair
    exactly, re-solve the stage games); they converge quadratically on these games but can
    cycle in general, so a stalled residual switches to Hoffman-Karp, which cannot.
    """
    eta = objective_eta(game) if eta is None else float(eta)
    t0 = time.perf_counter()
    stage = game.stage_cost()
    p = game.success
    mask_c = game.allowed_actions("controller")

    def controller_reply(y, init):  # Hoffman-Karp: the controller's exact reply to y, an MDP
        cost_c = np.einsum("sij,sj->si", stage, y)
        return mdp_policy_iteration(cost_c, y @ p.T, eta=eta, maximise=False, mask=mask_c, init=init)

    x, y, residual, it, method = strategy_iteration(
        lambda Q: _solve_stage(game, Q),
        lambda x, y: chain_values(*game.pair_chain(x, y, stage), eta),
        controller_reply,
        lambda u: stage if u is None else game.shapley(u, eta, stage),  # u = None: the myopic start
        tol, max_iter)
    # The stage games' equilibrium at the fixed point, evaluated exactly.
    value, u = chain_values(*game.pair_chain(x, y, stage), eta)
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
    K = int(horizon if horizon is not None else game.horizon)
    t0 = time.perf_counter()
    C = game.finite_state_cost(K)
    N, m, n = game.N, game.n_controller, game.n_attacker
    xs, ys = np.empty((K, N, m)), np.empty((K, N, n))
    V = np.zeros(N)
    for k in range(K - 1, -1, -1):
        V, xs[k], ys[k] = _solve_stage(game, game.finite_shapley(C[k], V))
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


def solve_tabular(game: TabularGame, tol: float = 1e-11, max_iter: int = 500) -> Solution:
    """Stationary equilibrium of a general tabular game (:mod:`dosrl.stochastic_game`): an
    estimated game, or one without the holding-time chain's structure."""
    sol = stochastic_game.solve(game, tol=tol, max_iter=max_iter)
    return Solution(
        objective="average" if game.eta == 1.0 else "discounted",
        value=sol.value,
        controller=sol.controller,
        attacker=sol.attacker,
        relative_values=sol.relative_values,
        iterations=sol.iterations,
        residual=sol.residual,
        solve_s=sol.solve_s,
        extra={"method": sol.method},
    )


def solve_network(game: NetworkGame, tol: float = 1e-11, max_iter: int = 500) -> Solution:
    """Stationary equilibrium of a network game on its product state space: strategy iteration
    with sparse policy evaluation (the renewal trick of the single chain does not apply).
    Refuses, with one line, a game too large to store (:meth:`NetworkGame.check_exact_size`).
    Policies are ``[N^K, k]`` over the row-major states.

    A game whose ``symmetry`` allows it and that has identical links is solved on its symmetric
    quotient (:mod:`dosrl.network_quotient`: its size refusal counts sorted states), whose
    equilibrium is one of the product game's; a :class:`QuotientNetworkGame` gets policies over its
    representatives, a product game those policies expanded to its states (refused, with its size,
    where they would not fit)."""
    t0 = time.perf_counter()
    reduced = quotient(game)
    reduced.check_exact_size()
    if isinstance(reduced, QuotientNetworkGame):
        sol = _solve_factored(reduced, tol, max_iter)
    else:
        sol = solve_tabular(reduced.tabular(), tol=tol, max_iter=max_iter)
    if isinstance(reduced, QuotientNetworkGame):  # the symmetric form of the same equilibrium
        sol.controller = reduced.symmetrise(sol.controller, "controller")
        sol.attacker = reduced.symmetrise(sol.attacker, "attacker")
    if reduced is not game:
        sol.extra["n_quotient_states"] = reduced.n_states
        sol.controller, sol.attacker = reduced.expand(sol.controller, "controller"), reduced.expand(sol.attacker,
                                                                                                    "attacker")
        sol.relative_values = reduced.expand_values(sol.relative_values)
    sol.solve_s = time.perf_counter() - t0
    return sol


def _solve_factored(game: NetworkGame, tol: float, max_iter: int) -> Solution:
    """Strategy iteration on a network game's factored law (never the ``S m n R`` cells of its
    tabular form): the Shapley games ``Q_s(i, j) = c(i, j) + sum_r p_ij(r) (c(n(s, r)) + eta
    u_{n(s, r)})`` from the ``[S, R]`` successors, sparse evaluations of the positional pairs."""
    eta = game.eta_objective
    probs, nxt, cost, act = game.outcome_probs, game.next_states, game.state_cost, game.action_cost

    def shapley(u):
        ahead = cost[nxt] if u is None else cost[nxt] + eta * u[nxt]  # [S, R]
        return act[None] + np.einsum("ijr,sr->sij", probs, ahead)

    def stage(Q):
        return tuple(t.numpy() for t in matrix_game.solve(torch.from_numpy(Q)))

    def evaluate(x, y):  # the positional pair as it stands (NetworkGame's chain, not symmetrised)
        return stochastic_game.chain_values(*NetworkGame.pair_chain(game, x, y), eta)

    def reply(y, init):
        return stochastic_game.mdp_policy_iteration(*NetworkGame.reply_mdp(game, y, "controller"), eta=eta,
                                                    maximise=False, init=init)

    x, y, residual, it, method = strategy_iteration(stage, evaluate, reply, shapley, tol, max_iter,
                                                    normwise=game.n_states > DIRECT_MAX_STATES)
    value, u = evaluate(x, y)
    return Solution(objective="average" if eta == 1.0 else "discounted", value=value, controller=x, attacker=y,
                    relative_values=u, iterations=it, residual=residual, extra={"method": method})


def solve(game: SchedulingGame | NetworkGame | TabularGame, tol: float = 1e-11, max_iter: int = 500) -> Solution:
    """Solve ``game`` under its own objective (a :class:`~dosrl.stochastic_game.TabularGame`
    under its ``eta``): any :class:`~dosrl.game_protocol.Game`, by the solver its structure
    allows. ``tol`` and ``max_iter`` bound the strategy iteration (not used by a finite horizon)."""
    if isinstance(game, TabularGame):
        return solve_tabular(game, tol=tol, max_iter=max_iter)
    if isinstance(game, NetworkGame):
        return solve_network(game, tol=tol, max_iter=max_iter)
    if game.objective == "finite":
        return solve_finite(game)
    return solve_stationary(game, tol=tol, max_iter=max_iter)
