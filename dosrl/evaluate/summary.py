"""Everything exact about one policy pair at once, under the game's own objective: what
``summary.json``, the training monitor and the reports show."""

from __future__ import annotations

import numpy as np

from ..game import SchedulingGame
from .finite import finite_best_response, finite_evaluate, finite_rates
from .stationary import evaluate_pair, nash_conv, thresholds

__all__ = ["policy_summary"]


def policy_summary(game: SchedulingGame, controller: np.ndarray, attacker: np.ndarray) -> dict:
    """Value, NashConv, both best responses, rates, mean levels, thresholds and stationary law of a pair.

    Stationary pairs (``[N, k]``) are judged under ``game.objective`` (average cost, or the
    ``(1 - eta)``-normalised discounted value); time-varying pairs (``[K, N, k]``) over the
    horizon ``K`` (Theorem 1). Thresholds are those of the first step's policies.
    """
    controller, attacker = np.asarray(controller, dtype=np.float64), np.asarray(attacker, dtype=np.float64)
    if controller.ndim == 3:
        C = game.finite_state_cost(controller.shape[0])
        value = finite_evaluate(game, controller, attacker, C)
        br_a = finite_best_response(game, controller, "attacker", C)
        br_c = finite_best_response(game, attacker, "controller", C)
        p_t, p_a = finite_rates(game, controller, attacker)
        first_c, first_a = controller[0], attacker[0]
        stationary = None
        levels = (None, None)
    else:
        pe = evaluate_pair(game, controller, attacker)
        nc = nash_conv(game, controller, attacker)
        value, br_a, br_c = pe.value, nc["attacker_best_response"], nc["controller_best_response"]
        p_t, p_a, stationary = pe.p_transmit, pe.p_attack, pe.stationary
        first_c, first_a = controller, attacker
        levels = tuple(float(stationary @ (p @ np.arange(p.shape[1]))) for p in (controller, attacker))
    return {
        "value": value,
        "nash_conv": br_a - br_c,
        "attacker_best_response": br_a,
        "controller_best_response": br_c,
        "p_transmit": p_t,
        "p_attack": p_a,
        # the stationary mean of the action index (0 = idle): the level played, multi-level games
        "mean_level_controller": levels[0],
        "mean_level_attacker": levels[1],
        "thresholds": {"controller": thresholds(first_c), "attacker": thresholds(first_a)},
        "stationary": stationary,
    }
