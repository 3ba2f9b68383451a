"""``method="kernel"``: the environments' own step kernels on raw tensors.

:class:`~dosrl.envs.SchedulingKernel` and :class:`~dosrl.envs.ClosedLoopKernel` take three
uniforms per step (controller, attacker, channel); the closed loop adds the plant's and the
sensor's Gaussian noise. This is the plain estimator's reference path (the fused one samples
the same law faster) and the only one that runs a transient Kalman filter (``system.P0``).
"""

from __future__ import annotations

import numpy as np
import torch

from ..envs import ClosedLoopKernel, SchedulingKernel
from ..game import SchedulingGame
from ..policies import cdf_table, inverse_cdf
from .common import Budget

__all__ = ["kernel", "start_states"]


def start_states(stationary: np.ndarray, run: Budget, start: str) -> torch.Tensor:
    """Holding times to start from: drawn from the pair's stationary law (no start-up bias on
    the scheduling game), or all 0 (``start`` other than ``"stationary"``)."""
    if start == "stationary":
        mu = torch.as_tensor(stationary, dtype=torch.float64, device=run.dev)
        return torch.multinomial(mu, run.batch, replacement=True, generator=run.gen)
    return torch.zeros(run.batch, dtype=torch.int64, device=run.dev)


class _Tally:
    """Cost totals per environment and counts of transmissions and attacks over measured steps."""

    def __init__(self, run: Budget):
        self.total = torch.zeros(run.batch, dtype=torch.float64, device=run.dev)
        self.n_tx = torch.zeros(run.batch, dtype=torch.int64, device=run.dev)
        self.n_at = torch.zeros(run.batch, dtype=torch.int64, device=run.dev)
        self.measured = run.measured

    def add(self, cost: torch.Tensor, a_c: torch.Tensor, a_a: torch.Tensor) -> None:
        self.total += cost
        self.n_tx += a_c != 0
        self.n_at += a_a != 0

    def rates(self) -> tuple[float, float]:
        return float(self.n_tx.sum()) / self.measured, float(self.n_at.sum()) / self.measured


def kernel(game: SchedulingGame, controller: np.ndarray, attacker: np.ndarray, run: Budget,
           tau: torch.Tensor) -> tuple[torch.Tensor, tuple[float, float]]:
    """Per-environment cost totals over the measured steps, and the transmission and attack
    rates, from the holding times ``tau``."""
    cdfs = (cdf_table(torch.as_tensor(controller, dtype=torch.float64, device=run.dev)),
            cdf_table(torch.as_tensor(attacker, dtype=torch.float64, device=run.dev)))
    steps = _scheduling_steps if run.env == "scheduling" else _closed_loop_steps
    tally = _Tally(run)
    steps(game, cdfs, run, tau, tally)
    return tally.total, tally.rates()


def _scheduling_steps(game: SchedulingGame, cdfs, run: Budget, tau: torch.Tensor, tally: _Tally) -> None:
    cdf_c, cdf_a = cdfs
    kern = SchedulingKernel(game, run.dev)
    for t in range(run.burn_in + run.steps):
        u = torch.rand(3, run.batch, generator=run.gen, device=run.dev, dtype=torch.float64)
        a_c, a_a = kern.enforce(tau, inverse_cdf(cdf_c, tau, u[0]), inverse_cdf(cdf_a, tau, u[1]))
        tau, cost, _ = kern.step(tau, a_c, a_a, u[2])
        if t >= run.burn_in:
            tally.add(cost, a_c, a_a)


def _closed_loop_steps(game: SchedulingGame, cdfs, run: Budget, tau: torch.Tensor, tally: _Tally) -> None:
    cdf_c, cdf_a = cdfs
    loop = ClosedLoopKernel(game, run.dev)
    x, xs, xbar = loop.initial_state((run.batch,), run.gen)
    k = torch.zeros(run.batch, dtype=torch.int64, device=run.dev)
    for t in range(run.burn_in + run.steps):
        u = torch.rand(3, run.batch, generator=run.gen, device=run.dev, dtype=torch.float64)
        z = torch.randn(run.batch, loop.n_x + loop.n_y, generator=run.gen, device=run.dev, dtype=torch.float64)
        tau_obs = tau.clamp(max=game.N - 1)  # the holding time is uncapped here; the policies see N - 1
        a_c, a_a = inverse_cdf(cdf_c, tau_obs, u[0]), inverse_cdf(cdf_a, tau_obs, u[1])
        x, xs, xbar, tau, cost, _, a_c, a_a = loop.step(
            x, xs, xbar, tau, k, a_c, a_a, u[2], z[:, : loop.n_x], z[:, loop.n_x:]
        )
        if t >= run.burn_in:
            tally.add(cost, a_c, a_a)
