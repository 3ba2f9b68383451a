"""How much of a pair's value sits in the deep, rarely visited holding times, and what the
closed loop pays when its holding time is not capped at ``N - 1``: the diagnostics that tell
whether a Monte Carlo run of a given length can be trusted (costs grow like ``rho(A)^(2 tau)``)."""

from __future__ import annotations

import numpy as np

from ..errors import ConfigError
from ..game import SchedulingGame
from .stationary import PairEvaluation, evaluate_pair

__all__ = ["rare_state_share", "untruncated_value"]


def rare_state_share(game: SchedulingGame, x: np.ndarray, y: np.ndarray, T: int, visits: float = 30.0,
                     ev: PairEvaluation | None = None) -> float:
    """Share of ``|J~|`` contributed by states expected to be visited fewer than ``visits``
    times in ``T`` steps. Costs grow like ``rho(A)^(2 tau)``: when this share is large a
    simulation of length ``T`` cannot see the states its average depends on, and its batch-means
    standard error understates the error (the estimate is biased low in practice). ``ev``: the
    pair's average-cost evaluation, if already computed."""
    ev = evaluate_pair(game, x, y, eta=1.0) if ev is None else ev
    contrib = np.abs(ev.stationary * ev.stage_cost)
    rare = ev.stationary * T < visits
    return float(contrib[rare].sum() / max(contrib.sum(), 1e-300))


def untruncated_value(game: SchedulingGame, x: np.ndarray, y: np.ndarray, max_extra: int = 20000,
                      ev: PairEvaluation | None = None) -> float:
    """Average cost of the pair in the *untruncated* game, the last state's play extended to all
    ``tau >= N - 1``: what the closed loop (whose holding time is not capped) actually pays.
    ``inf`` when the tail diverges (``(1 - q_{N-1}) rho(A)^2 >= 1``)."""
    from ..system import cost_table

    ev = evaluate_pair(game, x, y, eta=1.0) if ev is None else ev
    q = float(ev.arrival[-1])
    if q <= 0.0:
        return float("inf")
    fail = 1.0 - q
    ratio = fail * max(game.system.rho ** 2, 1.0)  # geometric rate of the tail's terms
    if ratio >= 1.0:
        return float("inf")
    L = int(min(max_extra, 1.5 * np.log(1e-17) / np.log(ratio) + 10)) if ratio > 0 else 1
    try:
        c = cost_table(game.system, game.N + L)
    except ConfigError:
        return float("inf")
    xs, ys = x[-1], y[-1]
    acost = float(xs @ game.action_cost @ ys)
    tail = c[game.N: game.N + L + 1]  # state cost after a failure from tau = N-1, N, ...
    weights = q * fail ** np.arange(tail.size)  # P(the tail excursion sits at depth t)
    if weights[-1] * tail[-1] > 1e-12 * abs(weights[:-1] @ tail[:-1]):
        return float("inf")  # not summable within max_extra steps: the tail diverges
    r_tail = acost + q * c[0] + fail * float(weights @ tail)
    r = ev.stage_cost
    # the mass at the aggregated state is spread geometrically over tau >= N-1; the stage cost
    # there is the tail's mean
    return float(ev.stationary[:-1] @ r[:-1] + ev.stationary[-1] * r_tail)
