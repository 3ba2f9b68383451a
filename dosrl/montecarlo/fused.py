"""``method="fused"``: one uniform per step draws the whole outcome.

Each step's controller action, attacker action and arrival are drawn together by Walker's alias
method over the per-state joint law ``pi_c(i | s) pi_a(j | s) P(arrival | i, j)`` (forced
actions at ``N - 1`` included); on the closed loop with steady gains the plant, filter and
controller update is one block-linear map given the arrival. The importance sampler
(:mod:`dosrl.montecarlo.importance`) draws from the same tables with a tilted channel.
"""

from __future__ import annotations

import numpy as np
import torch

from ..envs import ClosedLoopKernel
from ..game import SchedulingGame
from .common import Budget

__all__ = ["Outcomes", "fused", "joint_law", "linear_closed_loop"]


def _alias_tables(probs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Walker/Vose alias tables for each row of ``probs`` ([N, K]): ``(keep, alias)``."""
    N, K = probs.shape
    keep = np.ones((N, K))
    alias = np.tile(np.arange(K), (N, 1))
    scaled = probs * K
    for s_ in range(N):
        row = scaled[s_].copy()
        small = [k for k in range(K) if row[k] < 1.0]
        large = [k for k in range(K) if row[k] >= 1.0]
        while small and large:
            lo, hi = small.pop(), large.pop()
            keep[s_, lo], alias[s_, lo] = row[lo], hi
            row[hi] -= 1.0 - row[lo]
            (small if row[hi] < 1.0 else large).append(hi)
        for k in small + large:  # rounding leftovers keep themselves
            keep[s_, k] = 1.0
    return keep, alias


def joint_law(game: SchedulingGame, controller: np.ndarray, attacker: np.ndarray) -> np.ndarray:
    """``[N, m, n]``: the probability of each action pair in each state, forced pair included."""
    x, y = controller.copy(), attacker.copy()
    if game.forced is not None:
        x[-1], y[-1] = np.eye(game.n_controller)[game.forced[0]], np.eye(game.n_attacker)[game.forced[1]]
    return np.einsum("si,sj->sij", x, y)


class Outcomes:
    """The joint law of (controller action, attacker action, arrival) in every state, the
    arrival drawn with probability ``tilt * P(arrival | i, j)`` (tilt 1: the game's channel)."""

    def __init__(self, game: SchedulingGame, controller: np.ndarray, attacker: np.ndarray, device,
                 tilt: float = 1.0):
        joint = joint_law(game, controller, attacker)
        n, N = game.n_attacker, game.N
        p = game.success
        q = tilt * p  # the channel the simulation draws from
        law = np.stack([joint * (1.0 - q), joint * q], axis=-1).reshape(N, -1)  # outcome o = (i, j, arr)
        self.K = law.shape[1]
        keep, alias = _alias_tables(law)
        base = np.arange(N)[:, None] * self.K

        def t(a, dt=torch.float64):
            return torch.as_tensor(np.ascontiguousarray(a).reshape(-1), dtype=dt, device=device)

        self.keep = t(keep)
        # int32 indices halve the memory traffic of the gathers (N * K < 2^31 always here)
        self.alias = t(base + alias, torch.int32)  # global (state, outcome) index
        o = np.arange(self.K)
        self.i_of, self.j_of, self.arr_of = o // (2 * n), (o // 2) % n, o % 2
        arrived = np.tile(self.arr_of, N)
        nxt = np.where(arrived == 1, 0, np.repeat(game.next_state, self.K))
        acost = np.tile(game.action_cost[self.i_of, self.j_of], N)
        self.arrived = t(arrived)
        self.next_state = t(nxt, torch.int32)
        self.action_cost = t(acost)
        self.sched_cost = t(acost + game.state_cost[nxt])
        # log likelihood ratio (game's channel over the simulated one) of each outcome
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.stack([np.where(q < 1.0, (1.0 - p) / (1.0 - q), 1.0), np.where(q > 0, p / q, 1.0)], axis=-1)
        with np.errstate(divide="ignore"):
            self.log_lr = t(np.tile(np.log(ratio).reshape(-1), N))
        self.transmit = t(np.tile((self.i_of != 0).astype(float), N))
        self.attack = t(np.tile((self.j_of != 0).astype(float), N))

    def draw(self, tau: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Global outcome index ``tau * K + o`` from ``u ~ U[0, K)`` (int32 ``tau``; both are
        overwritten: this is the hot loop)."""
        k = u.to(torch.int32)
        idx = tau.mul_(self.K).add_(k)
        take = u.sub_(k) < self.keep.index_select(0, idx)
        return torch.where(take, idx, self.alias.index_select(0, idx))

    def rates(self, counts: torch.Tensor) -> tuple[float, float]:
        """Shares of transmissions and attacks among the outcomes counted (``[N * K]``)."""
        c = counts.reshape(-1, self.K).sum(0).double().cpu().numpy()
        total = c.sum()
        return float(c[self.i_of != 0].sum() / total), float(c[self.j_of != 0].sum() / total)


def linear_closed_loop(game: SchedulingGame, device):
    """``Z' = [x, xs, xhat] G' + [w, v]_std H'`` and the cost form ``Z Qc Z'`` (steady gains)."""
    s = game.system
    A, B, C, F, K = s.A, s.B, s.C, s.F, s.kalman_gain
    n, p = s.n_x, C.shape[0]
    I, Z0 = np.eye(n), np.zeros((n, n))
    BF = B @ F
    G = np.block([[A, Z0, -BF], [K @ C @ A, (I - K @ C) @ A, -BF], [Z0, Z0, A - BF]])
    LQ, LR = np.linalg.cholesky(s.Q), np.linalg.cholesky(s.R)
    H = np.block([[LQ, np.zeros((n, p))], [K @ C @ LQ, K @ LR], [np.zeros((n, n + p))]])
    Qc = np.zeros((3 * n, 3 * n))
    Qc[:n, :n] = s.W
    Qc[2 * n:, 2 * n:] = F.T @ s.U @ F  # u = -F xhat
    return tuple(torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float64, device=device) for a in (G.T, H.T, Qc))


def fused(game: SchedulingGame, controller: np.ndarray, attacker: np.ndarray, run: Budget,
          tau: torch.Tensor) -> tuple[torch.Tensor, tuple[float, float]]:
    """Per-environment cost totals over the measured steps, and the transmission and attack
    rates, from the holding times ``tau`` (steady gains on the closed loop)."""
    out = Outcomes(game, controller, attacker, run.dev)
    steps = _scheduling_steps if run.env == "scheduling" else _closed_loop_steps
    total, counts = steps(game, out, run, tau.to(torch.int32))
    return total, out.rates(counts)


def _scheduling_steps(game: SchedulingGame, out: Outcomes, run: Budget, tau: torch.Tensor):
    total = torch.zeros(run.batch, dtype=torch.float64, device=run.dev)
    counts = torch.zeros(game.N * out.K, dtype=torch.int64, device=run.dev)
    u = torch.empty(run.batch, dtype=torch.float64, device=run.dev)
    for t in range(run.burn_in + run.steps):
        j = out.draw(tau, u.uniform_(0.0, out.K, generator=run.gen))
        tau = out.next_state.index_select(0, j)
        if t >= run.burn_in:
            total += out.sched_cost.index_select(0, j)
            counts += torch.bincount(j, minlength=counts.numel())
    return total, counts


def _closed_loop_steps(game: SchedulingGame, out: Outcomes, run: Budget, tau: torch.Tensor):
    total = torch.zeros(run.batch, dtype=torch.float64, device=run.dev)
    counts = torch.zeros(game.N * out.K, dtype=torch.int64, device=run.dev)
    u = torch.empty(run.batch, dtype=torch.float64, device=run.dev)
    sys_ = game.system
    n, p = sys_.n_x, sys_.C.shape[0]
    Gt, Ht, Qc = linear_closed_loop(game, run.dev)
    x, xs, xbar = ClosedLoopKernel(game, run.dev).initial_state((run.batch,), run.gen)
    Z = torch.cat([x, xs, xbar], dim=1)
    N1 = game.N - 1
    for t in range(run.burn_in + run.steps):
        j = out.draw(tau.clamp(max=N1), u.uniform_(0.0, out.K, generator=run.gen))
        arrived = out.arrived.index_select(0, j)
        # xhat = xbar + arrived (xs - xbar) replaces xbar in place (Proposition 1)
        Z[:, 2 * n:].addcmul_(arrived.unsqueeze(1), Z[:, n:2 * n] - Z[:, 2 * n:])
        if t >= run.burn_in:
            total += ((Z @ Qc) * Z).sum(1) + out.action_cost.index_select(0, j)
            counts += torch.bincount(j, minlength=counts.numel())
        noise = torch.randn(run.batch, n + p, generator=run.gen, device=run.dev, dtype=torch.float32).to(torch.float64)
        Z = torch.addmm(noise @ Ht, Z, Gt)
        tau = (tau + 1) * (1 - arrived.to(torch.int32))
    return total, counts
