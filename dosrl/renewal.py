"""The holding-time chain of one plant, solved in ``O(N)``: the banded fast path behind
:class:`~dosrl.game.SchedulingGame`'s exact analysis (:mod:`dosrl.game_protocol`).

Every stationary pair induces a chain that from state ``s`` moves to ``0`` with probability
``q_s`` (arrival) and to ``n(s) = min(s + 1, N - 1)`` otherwise
(:meth:`~dosrl.game.SchedulingGame.pair_chain`). For a discount ``eta`` in ``(0, 1]``
(``eta = 1``: the average cost ``J~`` of eq. obja) the relative values ``u_s = V_s - V_0`` and
the normalised value ``W = (1 - eta) V_0`` (the average cost when ``eta = 1``) solve

    u_s + W = r_s + eta (1 - q_s) u_{n(s)},    u_0 = 0,

an upper-bidiagonal system: with ``U`` its matrix, ``W = (U^-1 r)_0 / (U^-1 1)_0`` (reward per
cycle over cycle length, the renewal-reward form) and ``u = U^-1 r - W U^-1 1``. One banded
solve is ``O(N)``, never forms ``1/(1 - eta)``-sized numbers, and so works at ``eta = 1 - 1e-8``.
The general sparse forms of the same solves, for any chain, are in :mod:`dosrl.stochastic_game`.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import solve_banded

from .stochastic_game import howard

__all__ = ["chain_values", "stationary_distribution", "mdp_policy_iteration"]

# With eta = 1 and q_{N-1} = 0 the last state is absorbing and U is singular; where state 0 does
# not reach it either (two recurrent classes) the gain from 0 is the limit of the normalised
# discounted value, which this eta reaches to ~1e-12 relative.
_ABSORBING_ETA = 1.0 - 1e-12


def chain_values(r: np.ndarray, q: np.ndarray, eta: float = 1.0) -> tuple[float, np.ndarray]:
    """Normalised value ``W`` and relative values ``u`` (``u_0 = 0``) of the chain ``(r, q)``.

    The renewal form above with the last state's ``1 / (1 - eta (1 - q_{N-1}))`` taken out: solved
    as written, ``U^-1 r`` and ``U^-1 1`` are of that size where the last state is nearly absorbing
    and ``u`` their difference, ~1e-3 absolute at ``q_{N-1} = 0``, a floor that stalled strategy
    iteration (docs/model.md, "Strategy iteration's stall rule"). With ``U'`` the matrix ``U`` whose last row is
    ``e_{N-1}``, ``U' [A_r, A_1, G] = [r, 1, e_{N-1}]`` (the first two zero in the last entry) and
    ``l = 1 - eta + eta q_{N-1}``: ``W = (l A_r0 + r_{N-1} G_0) / (l A_10 + G_0)`` and ``u = A_r - W
    A_1 + G (r_{N-1} A_10 - A_r0) / (l A_10 + G_0)``, the same algebra with no large numbers."""
    N = r.shape[0]
    ab = np.empty((2, N))
    ab[0, 0] = 0.0
    ab[0, 1:] = -eta * (1.0 - q[:-1])
    ab[1, :] = 1.0
    rhs = np.zeros((N, 3))
    rhs[:-1, 0], rhs[:-1, 1], rhs[-1, 2] = r[:-1], 1.0, 1.0
    A_r, A_1, G = solve_banded((0, 1), ab, rhs, check_finite=False).T
    last = (1.0 - eta) + eta * q[-1]
    den = last * A_1[0] + G[0]
    if not den > 0.0:  # absorbing and not reached from 0: two recurrent classes
        return _renewal_values(r, q, _ABSORBING_ETA)
    W = (last * A_r[0] + r[-1] * G[0]) / den
    u = A_r - W * A_1 + G * ((r[-1] * A_1[0] - A_r[0]) / den)
    u[0] = 0.0
    return float(W), u


def _renewal_values(r: np.ndarray, q: np.ndarray, eta: float) -> tuple[float, np.ndarray]:
    """The renewal-reward form of the module docstring (relative to state 0)."""
    N = r.shape[0]
    fail = 1.0 - q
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
