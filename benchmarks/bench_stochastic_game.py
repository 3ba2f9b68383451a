"""How far the general tabular solver (``dosrl.stochastic_game``) scales on product state spaces.

Groundwork for networks of plants (docs/results/stochastic_game.md): K copies of the paper's plant share a
channel, the controller polls one sensor per step (or none), the jammer attacks one link (or
none), and the state is the vector of holding times, ``N^K`` states with ``(K + 1)^2`` action
pairs each. The game is built here as a plain ``TabularGame`` for timing only (per-link
``lam``, ``lam_a``, ``c_s``, ``c_a`` of the paper, stage cost ``sum_k c_k[tau_k']``); it is not
the ``game=network`` contract.

Prints, per size: states, cells, transitions, the solve time and its strategy iterations, and
the NashConv of the solution by the solver's own best responses (a consistency check; 0 up to
rounding). Targets (docs/results/stochastic_game.md): K = 2, N = 50 <= 1 s; K = 3, N = 30 <= 60 s.

    python benchmarks/bench_stochastic_game.py            # K = 2 (N = 20, 50), K = 3 (N = 10, 20, 30)
    python benchmarks/bench_stochastic_game.py --quick    # K = 2, N = 50 only
"""

from __future__ import annotations

import argparse
import itertools
import time

import numpy as np
import scipy.sparse as sp

from dosrl.config import build_model
from dosrl.stochastic_game import TabularGame, nash_conv, solve


def product_game(K: int, N: int, lam=0.95, lam_a=0.4, c_s=2000.0, c_a=2000.0) -> TabularGame:
    _, single = build_model([f"game.N={N}", "game.force_last=false"])
    c = single.state_cost
    shape = (N,) * K
    S = N**K
    taus = np.array(np.unravel_index(np.arange(S), shape)).T  # [S, K]
    acts = K + 1  # 0: nobody / no attack, k + 1: sensor / link k
    rows, cols, vals = [], [], []
    cost = np.empty((S, acts, acts))
    for i, j in itertools.product(range(acts), range(acts)):
        cell = (np.arange(S) * acts + i) * acts + j
        fail = np.minimum(taus + 1, N - 1)
        base = -c_a * (j > 0) + c_s * (i > 0)
        if i == 0:  # no transmission: every holding time grows
            nxt = np.ravel_multi_index(fail.T, shape)
            rows.append(cell), cols.append(nxt), vals.append(np.ones(S))
            cost[:, i, j] = base + c[fail].sum(1)
            continue
        k = i - 1
        p = lam_a if j == i else lam
        arrive = fail.copy()
        arrive[:, k] = 0
        for nxt_tau, prob in ((arrive, p), (fail, 1.0 - p)):
            rows.append(cell), cols.append(np.ravel_multi_index(nxt_tau.T, shape)), vals.append(np.full(S, prob))
        cost[:, i, j] = base + p * c[arrive].sum(1) + (1 - p) * c[fail].sum(1)
    T = sp.csr_array((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(S * acts * acts, S))
    T.sum_duplicates()
    return TabularGame(cost, T)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    sizes = [(2, 50)] if args.quick else [(2, 20), (2, 50), (3, 10), (3, 20), (3, 30)]
    targets = {(2, 50): 1.0, (3, 30): 60.0}
    print(f"{'K':>2s} {'N':>4s} {'states':>8s} {'cells':>9s} {'nnz':>9s} | {'build s':>8s} {'solve s':>8s} "
          f"{'iters':>5s} {'method':>13s} | {'value':>10s} {'NashConv/value':>14s} {'target':>8s}")
    for K, N in sizes:
        t = time.perf_counter()
        game = product_game(K, N)
        build_s = time.perf_counter() - t
        sol = solve(game, tol=1e-9)
        nc = nash_conv(game, sol.controller, sol.attacker)["nash_conv"] / sol.value
        target = targets.get((K, N))
        verdict = "" if target is None else f"{'met' if sol.solve_s <= target else 'NOT met'} ({target:g} s)"
        S, m, n = game.shape
        print(f"{K:2d} {N:4d} {S:8d} {S * m * n:9d} {game.transitions.nnz:9d} | {build_s:8.2f} {sol.solve_s:8.2f} "
              f"{sol.iterations:5d} {sol.method:>13s} | {sol.value:10.2f} {nc:14.2e} {verdict}", flush=True)


if __name__ == "__main__":
    main()
