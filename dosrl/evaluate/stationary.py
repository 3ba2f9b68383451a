"""Exact evaluation of stationary pairs in G^N: values, stationary laws, best responses, NashConv.

Every stationary pair induces a chain that from state ``s`` moves to ``0`` with probability
``q_s`` (arrival) and to ``n(s) = min(s + 1, N - 1)`` otherwise
(:meth:`~dosrl.game.SchedulingGame.pair_chain`). For a discount ``eta`` in ``(0, 1]``
(``eta = 1``: the average cost ``J~`` of eq. obja) the relative values ``u_s = V_s - V_0`` and
the normalised value ``W = (1 - eta) V_0`` (the average cost when ``eta = 1``) solve

    u_s + W = r_s + eta (1 - q_s) u_{n(s)},    u_0 = 0,

an upper-bidiagonal system: with ``U`` its matrix, ``W = (U^-1 r)_0 / (U^-1 1)_0`` (reward per
cycle over cycle length, the renewal-reward form) and ``u = U^-1 r - W U^-1 1``. One banded
solve is ``O(N)``, never forms ``1/(1 - eta)``-sized numbers, and so works at ``eta = 1 - 1e-8``.

Conventions: policies are arrays ``[N, m]`` (controller) and ``[N, n]`` (attacker) of action
probabilities; action 0 is "idle" (no transmission / no attack), so ``p_transmit`` and
``p_attack`` are the stationary probabilities of a non-zero action.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_banded

from ..errors import ConfigError
from ..game import SchedulingGame
from ..stochastic_game import howard

__all__ = [
    "chain_values",
    "stationary_distribution",
    "PairEvaluation",
    "evaluate_pair",
    "check_policy",
    "mdp_policy_iteration",
    "best_response",
    "nash_conv",
    "thresholds",
    "objective_eta",
]

# With eta = 1 and q_{N-1} = 0 the last state is absorbing and U is singular; the gain is then
# the limit of the normalised discounted value, which this eta reaches to ~1e-12 relative.
_ABSORBING_ETA = 1.0 - 1e-12


def objective_eta(game: SchedulingGame) -> float:
    """The ``eta`` the stationary objectives use: 1 for the average cost, else ``game.eta``."""
    return 1.0 if game.objective == "average" else game.eta


def chain_values(r: np.ndarray, q: np.ndarray, eta: float = 1.0) -> tuple[float, np.ndarray]:
    """Normalised value ``W`` and relative values ``u`` (``u_0 = 0``) of the chain ``(r, q)``."""
    N = r.shape[0]
    fail = 1.0 - q
    last = 1.0 - eta * fail[-1]
    if last <= 0.0:
        eta = _ABSORBING_ETA
        last = 1.0 - eta * fail[-1]
    ab = np.empty((2, N))
    ab[0, 0] = 0.0
    ab[0, 1:] = -eta * fail[:-1]
    ab[1, :] = 1.0
    ab[1, -1] = last
    sol = solve_banded((0, 1), ab, np.stack([r, np.ones(N)], axis=1), check_finite=False)
    W = sol[0, 0] / sol[0, 1]
    u = sol[:, 0] - W * sol[:, 1]
    u[0] = 0.0
    return float(W), u


def stationary_distribution(q: np.ndarray) -> np.ndarray:
    """Long-run state distribution of the chain started in state 0.

    ``mu_s`` is proportional to the survival ``prod_{t<s} (1 - q_t)``, with the aggregated last
    state holding ``mu_{N-2} (1 - q_{N-2}) / q_{N-1}``; if the last state is absorbing and
    reachable it carries all the mass.
    """
    N = q.shape[0]
    fail = np.clip(1.0 - q, 0.0, 1.0)
    surv = np.ones(N)
    surv[1:] = np.cumprod(fail[:-1])
    if q[-1] > 0:
        surv[-1] = surv[-1] / q[-1]
    elif surv[-1] > 0:
        out = np.zeros(N)
        out[-1] = 1.0
        return out
    return surv / surv.sum()


@dataclass(repr=False)
class PairEvaluation:
    value: float  # average cost J~ (eta = 1) or (1 - eta)-normalised value from state 0
    relative_values: np.ndarray
    stationary: np.ndarray
    p_transmit: float
    p_attack: float
    arrival: np.ndarray  # q_s
    stage_cost: np.ndarray  # r_s, the expected stage cost from state s

    def __repr__(self) -> str:
        return (f"PairEvaluation(value = {self.value:.6g}, p_transmit = {self.p_transmit:.4f}, "
                f"p_attack = {self.p_attack:.4f}, N = {self.stationary.shape[0]})")


def check_policy(game: SchedulingGame, p, player: str) -> np.ndarray:
    """``p`` as a float64 ``[N, k]`` table of probability vectors for ``player``, or a ConfigError."""
    p = np.asarray(p, dtype=np.float64)
    k = game.n_actions(player)
    if p.shape != (game.N, k):
        raise ConfigError(f"the {player} policy must have shape ({game.N}, {k}) for this game, got {p.shape}")
    if np.any(p < -1e-12) or np.any(np.abs(p.sum(-1) - 1.0) > 1e-9):
        raise ConfigError(f"the {player} policy must hold probability vectors (non-negative, summing to 1)")
    return p


def evaluate_pair(game: SchedulingGame, x: np.ndarray, y: np.ndarray, eta: float | None = None) -> PairEvaluation:
    """Exact value, stationary law, ``p_transmit`` and ``p_attack`` of a stationary pair."""
    x, y = check_policy(game, x, "controller"), check_policy(game, y, "attacker")
    eta = objective_eta(game) if eta is None else eta
    r, q = game.pair_chain(x, y)
    W, u = chain_values(r, q, eta)
    mu = stationary_distribution(q)
    return PairEvaluation(
        value=W,
        relative_values=u,
        stationary=mu,
        p_transmit=float(mu @ (1.0 - x[:, 0])),
        p_attack=float(mu @ (1.0 - y[:, 0])),
        arrival=q,
        stage_cost=r,
    )


def mdp_policy_iteration(
    cost: np.ndarray,
    success: np.ndarray,
    *,
    eta: float,
    maximise: bool,
    mask: np.ndarray | None = None,
    init: np.ndarray | None = None,
    max_iter: int = 10_000,
) -> tuple[float, np.ndarray, np.ndarray]:
    """Howard's policy iteration for a one-player problem on the holding-time chain.

    ``cost[s, k]`` and ``success[s, k]`` are the expected stage cost and arrival probability of
    action ``k`` in state ``s``. Returns ``(W, u, actions)``. Each evaluation is one banded solve.
    """
    N, K = cost.shape
    sign = -1.0 if maximise else 1.0
    obj = sign * cost if mask is None else np.where(mask, sign * cost, np.inf)
    nxt = np.minimum(np.arange(N) + 1, N - 1)
    rows = np.arange(N)
    return howard(obj, lambda a: chain_values(cost[rows, a], success[rows, a], eta),
                  lambda u: sign * eta * (1.0 - success) * u[nxt][:, None], init, max_iter)


def best_response(
    game: SchedulingGame, policy: np.ndarray, player: str, eta: float | None = None
) -> tuple[float, np.ndarray]:
    """Best response of ``player`` (``'controller'`` or ``'attacker'``) to the other player's
    stationary ``policy``: ``(value, deterministic policy as one-hot [N, k])``."""
    eta = objective_eta(game) if eta is None else eta
    stage, p = game.stage_cost(), game.success
    if player == "controller":
        y = check_policy(game, policy, "attacker")
        cost = np.einsum("sij,sj->si", stage, y)
        W, _, a = mdp_policy_iteration(cost, y @ p.T, eta=eta, maximise=False, mask=game.allowed_actions(player))
    elif player == "attacker":
        x = check_policy(game, policy, "controller")
        cost = np.einsum("si,sij->sj", x, stage)
        W, _, a = mdp_policy_iteration(cost, x @ p, eta=eta, maximise=True, mask=game.allowed_actions(player))
    else:
        raise ConfigError(f"player must be 'controller' or 'attacker', got {player!r}")
    return W, np.eye(game.n_actions(player))[a]


def nash_conv(game: SchedulingGame, x: np.ndarray, y: np.ndarray, eta: float | None = None) -> dict:
    """Theorem 2's epsilon, measured: ``max_a J(x, a) - min_c J(c, y)`` (>= 0, 0 at equilibrium).

    Also returns each side's gain from deviating (``attacker_gain = max_a J(x, a) - J(x, y)``,
    ``controller_gain = J(x, y) - min_c J(c, y)``).
    """
    value = evaluate_pair(game, x, y, eta).value
    br_a, _ = best_response(game, x, "attacker", eta)
    br_c, _ = best_response(game, y, "controller", eta)
    return {
        "nash_conv": br_a - br_c,
        "value": value,
        "attacker_best_response": br_a,
        "controller_best_response": br_c,
        "attacker_gain": br_a - value,
        "controller_gain": value - br_c,
    }


def thresholds(policy: np.ndarray) -> int | None:
    """Smallest state with ``P(action != 0) >= 0.5`` (eq. thres), or None if there is none.

    Exact equilibria may mix at one boundary state (docs/model.md, trap 6): a summary only.
    """
    active = 1.0 - np.asarray(policy)[..., 0] >= 0.5
    idx = np.flatnonzero(active)
    return int(idx[0]) if idx.size else None
