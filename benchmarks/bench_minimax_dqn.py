"""Minimax-DQN against the exact solver and tabular Nash-Q (docs/results/minimax_dqn.md).

Targets: paper system, N = 50, lam_a in {0.4, 0.6}: NashConv <= 1% of the exact value; the
large-N setting (system=integrator game=lossy game.N=5000): NashConv <= 2% within 10 minutes on
2 CPU cores, with tabular Nash-Q under the same wall-clock budget shown to be worse. Prints
env-steps/s and gradient-steps/s, and says which targets are missed.

    python benchmarks/bench_minimax_dqn.py                          # docs/results/minimax_dqn.md's budgets (~25 min)
    python benchmarks/bench_minimax_dqn.py --paper-s 60 --large-s 150   # shorter budgets
"""

from __future__ import annotations

import argparse
import time
import warnings

import torch

from dosrl.config import build_model
from dosrl.envs import SchedulingGameEnv
from dosrl.evaluate import nash_conv
from dosrl.solvers.exact import solve
from dosrl.solvers.minimax_dqn import DQNSettings, MinimaxDQN
from dosrl.solvers.nash_q import NashQ, NashQSettings


def game_of(overrides):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return build_model(overrides)[1]


def run_for(learner, seconds: float, game, exact_value: float, policy, marks=(0.25, 0.5, 1.0)):
    """Train for ``seconds`` of wall clock; the exact NashConv / J~ at the given fractions of it
    (evaluation time excluded)."""
    g0 = getattr(learner, "grad_steps", 0)
    trained, rel = 0.0, []
    for mark in marks:
        t0 = time.perf_counter()
        while trained + time.perf_counter() - t0 < mark * seconds:
            learner.update()
        trained += time.perf_counter() - t0
        x, y = policy(learner)
        rel.append(nash_conv(game, x, y)["nash_conv"] / exact_value)
    return rel, trained, learner.env_steps / trained, (getattr(learner, "grad_steps", 0) - g0) / trained


def dqn_policy(learner):
    _, x, y = learner.tables()
    return x.numpy(), y.numpy()


def dqn_report(game, seconds, settings: DQNSettings, label: str, target: float) -> float:
    ex = solve(game)
    learner = MinimaxDQN(SchedulingGameEnv(game, seed=1), settings)
    rel, dt, env_rate, grad_rate = run_for(learner, seconds, game, ex.value, dqn_policy)
    trail = ", ".join(f"{r:.4f}" for r in rel)
    print(f"  {label:22s} minimax-DQN NashConv/J~ at 1/4, 1/2, all of the budget: {trail} (target {target:.2f})"
          f"{'' if rel[-1] <= target else '  <- missed'}; {learner.env_steps:.3g} env steps in {dt:.0f} s: "
          f"{env_rate:.3g} env-steps/s, {grad_rate:.3g} grad-steps/s, {learner.target_updates} target updates")
    return rel[-1]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--paper-s", type=float, default=120.0, help="wall-clock budget per paper-game run")
    ap.add_argument("--large-s", type=float, default=600.0, help="wall-clock budget per learner at N = 5000")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--parts", default="paper,large", help="comma-separated: paper, large")
    args = ap.parse_args()
    torch.set_num_threads(2)
    long = dict(steps=10**12, seed=args.seed)  # the wall-clock budget decides
    parts = args.parts.split(",")
    if "paper" in parts:
        print(f"paper system, N = 50 ({args.paper_s:.0f} s each):")
        for lam in (0.4, 0.6):
            dqn_report(game_of([f"game.lam_a={lam}"]), args.paper_s, DQNSettings(**long), f"lam_a = {lam}", 0.01)
    if "large" not in parts:
        return
    print(f"large N: system=integrator game=lossy game.N=5000 ({args.large_s:.0f} s per learner):")
    g = game_of(["system=integrator", "game=lossy", "game.N=5000"])
    ex = solve(g)
    dqn_report(g, args.large_s, DQNSettings(**long), "N = 5000", 0.02)
    # the online algorithm, against which docs/results/minimax_dqn.md's comparison was measured (the default for this
    # objective, variance_reduced, is measured on the large-N family: bench_large_n.py)
    nq = NashQ(SchedulingGameEnv(g, seed=1), NashQSettings(algorithm="online", steps=10**12, eps_decay_steps=10**9,
                                                            reset_prob=0.1, seed=args.seed))
    rel, dt, env_rate, _ = run_for(nq, args.large_s, g, ex.value, lambda q: (q.x.numpy(), q.y.numpy()))
    trail = ", ".join(f"{r:.4f}" for r in rel)
    print(f"  {'N = 5000':22s} tabular Nash-Q NashConv/J~ at 1/4, 1/2, all of the budget: {trail}; "
          f"{nq.env_steps:.3g} env steps in {dt:.0f} s ({env_rate:.3g} env-steps/s)")


if __name__ == "__main__":
    main()
