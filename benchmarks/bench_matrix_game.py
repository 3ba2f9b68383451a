"""Throughput of the batched exact m x n zero-sum solver (float64, 2 threads), with the ratio to
SciPy's HiGHS (one LP per game and player) measured in the same run, and the accuracy of both.

    python benchmarks/bench_matrix_game.py

Targets (docs/results/matrix_game.md): 3x3 >= 1e6 games/s, 4x4 >= 3e5, up to 16x16 >= 1e4.
"""

from __future__ import annotations

import argparse
import time

import torch

from dosrl.matrix_game import exploitability, solve, solve_lp

TARGETS = {(3, 3): 1e6, (4, 4): 3e5, (8, 8): 1e4, (16, 16): 1e4}


def rate(fn, Q, repeats=3) -> float:
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        fn(Q)
        best = min(best, time.perf_counter() - t)
    return Q.shape[0] / best


def main() -> None:
    argparse.ArgumentParser(description=__doc__.splitlines()[0]).parse_args()  # --help; no options
    torch.set_num_threads(2)
    g = torch.Generator().manual_seed(0)
    print("batched exact solver (simplex) against SciPy HiGHS, random N(0, 1) games, float64:")
    for (m, n), target in TARGETS.items():
        B = max(2000, int(3 * target))
        Q = torch.randn(B, m, n, generator=g, dtype=torch.float64)
        solve(Q[:1000])  # warm-up
        ours = rate(solve, Q)
        small = Q[:300]
        highs = rate(solve_lp, small, repeats=1)
        v, x, y = solve(Q)
        v_lp, _, _ = solve_lp(small)
        spread = Q.amax((1, 2)) - Q.amin((1, 2))
        expl = float((exploitability(Q, x, y) / spread).max())
        dv = float(((v[:300] - v_lp).abs() / spread[:300]).max())
        print(f"  {m:2d}x{n:<2d}  {ours:9.3g} games/s (target {target:.0e}{'' if ours >= target else ', MISSED'}); "
              f"HiGHS {highs:6.3g} games/s -> ratio {ours / highs:7.3g}x; max exploitability / spread {expl:.1e}, "
              f"|v - v_HiGHS| / spread {dv:.1e}")


if __name__ == "__main__":
    main()
