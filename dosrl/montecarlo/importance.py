"""``method="importance"``: regenerative importance sampling.

The holding time returns to 0 at every arrival, so the average cost is (expected cost of a
cycle) / (expected cycle length). Cycles are simulated with the arrival probabilities scaled by
a ``tilt`` in (0, 1] (long outages, which carry the heavy tail's cost, become likely), each
weighted by its likelihood ratio; only the channel's draws change. The tilt minimises the
estimator's exact asymptotic variance (:func:`importance_variance`, :func:`choose_tilt`).

Every environment starts at a cycle's start and lets the cycle in progress at ``T`` finish; the
standard error is the ratio estimator's (delta method) over the independent environments.
"""

from __future__ import annotations

import time
import warnings

import numpy as np
import torch

from ..envs import ClosedLoopKernel
from ..errors import ConfigError
from ..game import SchedulingGame
from .common import Budget, MCResult, build_result
from .fused import Outcomes, joint_law, linear_closed_loop

__all__ = ["choose_tilt", "importance", "importance_variance"]

_PACK = 2.0**26  # transmissions + _PACK * attacks of a cycle, exact in float64 for cycles < 2^26 steps


def importance_variance(game: SchedulingGame, controller: np.ndarray, attacker: np.ndarray, value: float,
                        tilts) -> tuple[np.ndarray, np.ndarray]:
    """The regenerative importance-sampling estimator's exact asymptotic variance, per tilt.

    A cycle starts at holding time 0 and ends at the next arrival; the simulation draws arrivals
    with probability ``tilt * P(arrival | i, j)`` and weights the cycle by its likelihood ratio
    ``w``. With ``D = sum over the cycle of (cost - value)``, the estimator
    ``sum w C / sum w L`` has ``T Var -> E~[w^2 D^2] E~[L] / E[L]^2`` (delta method; ``E~``
    under the tilted channel). The second moments obey, from state ``s`` with one-step outcomes
    ``o`` (tilted probability ``p~_o``, ratio ``r_o``, cost deviation ``d_o``) that either end
    the cycle or move to ``n(s)``,

        A_s = E~[w^2],  B_s = E~[w^2 D],  C_s = E~[w^2 D^2]  (from s to the cycle's end):
        A_s = sum_end p~ r^2 + sum_go p~ r^2 A_n,
        B_s = sum_end p~ r^2 d + sum_go p~ r^2 (d A_n + B_n),
        C_s = sum_end p~ r^2 d^2 + sum_go p~ r^2 (d^2 A_n + 2 d B_n + C_n),

    solved backwards from the self-looping last state (where ``sum_go p~ r^2 < 1`` is needed for
    a finite variance). Returns ``(T Var, E~[L])`` for every tilt (``inf`` where infinite).
    """
    tilts = np.atleast_1d(np.asarray(tilts, dtype=np.float64))
    joint = joint_law(game, controller, attacker)[None]  # [1, N, m, n]
    p = game.success[None, None]
    q = tilts[:, None, None, None] * p  # [K, 1, m, n]
    ac = game.action_cost[None, None]
    d_end = ac + game.state_cost[0] - value
    d_go = ac + game.state_cost[game.next_state][None, :, None, None] - value
    with np.errstate(divide="ignore", invalid="ignore"):
        r_end = np.where(q > 0, p / q, 0.0)
        r_go = np.where(q < 1, (1.0 - p) / (1.0 - q), 0.0)
    end, go = joint * q * r_end**2, joint * (1.0 - q) * r_go**2  # p~ r^2
    E1, F1 = end.sum((2, 3)), go.sum((2, 3))
    E2, F2 = (end * d_end).sum((2, 3)), (go * d_go).sum((2, 3))
    E3, F3 = (end * d_end**2).sum((2, 3)), (go * d_go**2).sum((2, 3))
    # failure probabilities, tilted and the game's own: the cycle lengths E~[L] and E[L]
    stay = np.concatenate([(joint * (1.0 - q)).sum((2, 3)), (joint * (1.0 - p)).sum((2, 3))])
    with np.errstate(divide="ignore", invalid="ignore"):
        loop = 1.0 - F1[:, -1]
        A = E1[:, -1] / loop
        B = (E2[:, -1] + F2[:, -1] * A) / loop
        C = (E3[:, -1] + F3[:, -1] * A + 2 * F2[:, -1] * B) / loop
        L = 1.0 / (1.0 - stay[:, -1])
        for s_ in range(game.N - 2, -1, -1):
            A, B, C = (E1[:, s_] + F1[:, s_] * A, E2[:, s_] + F2[:, s_] * A + F1[:, s_] * B,
                       E3[:, s_] + F3[:, s_] * A + 2 * F2[:, s_] * B + F1[:, s_] * C)
            L = 1.0 + stay[:, s_] * L
    L, cycle = L[:-1], L[-1]  # E[L]: the mean return time to 0
    var = np.where((loop > 0) & np.isfinite(C) & (C >= 0), C * L / cycle**2, np.inf)
    return var, np.where(np.isfinite(L), L, np.inf)


def choose_tilt(game: SchedulingGame, controller: np.ndarray, attacker: np.ndarray, value: float) -> float:
    """The tilt in (0, 1] that minimises :func:`importance_variance` (a grid, then a finer one)."""
    grid = np.linspace(0.02, 1.0, 50)
    var, _ = importance_variance(game, controller, attacker, value, grid)
    best = grid[int(np.argmin(var))]
    fine = np.clip(np.linspace(best - 0.02, best + 0.02, 21), 0.005, 1.0)
    var, _ = importance_variance(game, controller, attacker, value, fine)
    return float(fine[int(np.argmin(var))])




def importance(game: SchedulingGame, controller: np.ndarray, attacker: np.ndarray, run: Budget, value: float,
               lqg_constant: float, tilt: float | None, **diagnostics) -> MCResult:
    """Run the cycles (:func:`_cycles`) at ``tilt`` (None: :func:`choose_tilt`) and form the
    ratio estimate, its delta-method standard error over the independent environments, the
    rates and the effective sample size; ``value`` is the pair's exact ``J~``."""
    chosen = choose_tilt(game, controller, attacker, value) if tilt is None else float(tilt)
    var, length = importance_variance(game, controller, attacker, value, [chosen])
    if run.T < length[0]:
        raise ConfigError(f"eval.T = {run.T} is smaller than one cycle's expected length under the tilt "
                          f"({length[0]:.3g} steps at eval.tilt = {chosen:.3g}): raise eval.T")
    finite = bool(np.isfinite(var[0]))
    if not finite:  # stacklevel: the caller of dosrl.montecarlo.monte_carlo
        warnings.warn(f"eval.tilt = {chosen:.3g} gives the importance-sampling estimator an infinite variance on "
                      "this pair: its standard error cannot be trusted (leave eval.tilt null to choose one)",
                      stacklevel=4)
    t0 = time.perf_counter()
    acc, simulated, cycles, measured = _cycles(game, controller, attacker, run, chosen)
    seconds = time.perf_counter() - t0
    Y, X = acc["Y"], acc["X"]
    total_x = float(X.sum())
    avg = float(Y.sum()) / total_x
    D = Y - avg * X  # per environment: independent replicates of the ratio's linearisation
    batch = run.batch
    stderr = float(torch.sqrt((D * D).sum() / (batch * (batch - 1))) / (total_x / batch)) if batch > 1 else float("nan")
    w, w2 = float(acc["w"].sum()), float(acc["w2"].sum())
    ess = w * w / w2 if w2 > 0 else 0.0
    return build_result(
        run, avg_cost=avg, stderr=stderr, rates=(float(acc["tx"].sum()) / total_x, float(acc["at"].sum()) / total_x),
        exact_value=value, lqg_constant=lqg_constant, N=game.N, steps=measured, simulated_steps=simulated,
        seconds=seconds, method="importance", reliable=finite and ess >= 1000, tilt=chosen, ess=ess, cycles=cycles,
        predicted_stderr=float(np.sqrt(var[0] / max(run.measured, 1))) if finite else None, **diagnostics,
    )


class _SeparatedLoop:
    """The closed loop with steady gains, its plant cost in the separated form ``e'Me + w'Sw``.

    That form differs from ``x'Wx + u'Uu`` by ``x'Sx - x+'Sx+`` and a martingale increment,
    both of zero mean, and depends on the past only through the sensor's filter error, which the
    channel does not touch: so each cycle regenerates the cost the weights reweight, while the
    plant and its noise are simulated as usual. ``measuring`` marks the environments whose
    cycles count (from their first arrival after the burn-in).
    """

    def __init__(self, game: SchedulingGame, run: Budget):
        f64 = {"dtype": torch.float64, "device": run.dev}
        sys_ = game.system
        self.n, self.p = sys_.n_x, sys_.C.shape[0]
        self.Gt, self.Ht, _ = linear_closed_loop(game, run.dev)
        self.M = torch.as_tensor(sys_.M, **f64)
        self.S = torch.as_tensor(sys_.S, **f64)
        self.LQt = torch.as_tensor(np.linalg.cholesky(sys_.Q).T, **f64)
        x, xs, xbar = ClosedLoopKernel(game, run.dev).initial_state((run.batch,), run.gen)
        self.Z = torch.cat([x, xs, xbar], dim=1)
        self.measuring = torch.zeros(run.batch, dtype=torch.bool, device=run.dev)

    def step(self, arrival: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
        """Apply the arrivals (0/1) and one step of the loop; the step's plant cost."""
        n, Z = self.n, self.Z
        Z[:, 2 * n:].addcmul_(arrival.to(torch.float64).unsqueeze(1), Z[:, n:2 * n] - Z[:, 2 * n:])
        noise = torch.randn(Z.shape[0], n + self.p, generator=gen, dtype=torch.float64, device=Z.device)
        e = Z[:, :n] - Z[:, 2 * n:]
        w = noise[:, :n] @ self.LQt
        self.Z = torch.addmm(noise @ self.Ht, Z, self.Gt)
        return ((e @ self.M) * e).sum(1) + ((w @ self.S) * w).sum(1)

    def keep(self, keep: torch.Tensor) -> None:
        self.Z, self.measuring = self.Z[keep], self.measuring[keep]


def _cycles(game: SchedulingGame, controller: np.ndarray, attacker: np.ndarray, run: Budget, tilt: float):
    """Every environment runs whole cycles (holding time 0 to the next arrival) under the tilted
    channel; new cycles start until ``run.steps`` steps, the one in progress then runs to its
    end (a stopping rule on the past, so no cycle-length bias). The scheduling game's stage cost
    is the environment's; the closed loop's is :class:`_SeparatedLoop`'s plus the action costs.

    Returns per-environment sums over complete cycles (weighted cost ``Y``, weighted length
    ``X``, weighted transmissions and attacks, the weights' sum and sum of squares), the steps
    simulated, the number of complete cycles and the steps they hold.
    """
    out = Outcomes(game, controller, attacker, run.dev, tilt=tilt)
    f64 = {"dtype": torch.float64, "device": run.dev}
    batch, burn_in, gen = run.batch, run.burn_in, run.gen
    closed = run.env == "closed_loop"
    loop = _SeparatedLoop(game, run) if closed else None
    # one gather a step: per outcome the cost (the closed loop adds the plant's to the action
    # cost), transmitted + 2^26 attacked (split again when a cycle ends), the log ratio, 1 (the
    # length) and the next holding time; the arrival is the outcome index's parity (K = 2 m n)
    table = torch.stack([out.action_cost if closed else out.sched_cost, out.transmit + _PACK * out.attack,
                         out.log_lr, torch.ones_like(out.log_lr), out.next_state.to(torch.float64)], dim=1)
    # (rows of [outcomes, 5] gather ~5x faster than columns of [5, outcomes])
    cyc = torch.zeros(batch, 5, **f64)  # the cycle in progress: cost, packed counts, log w, length (, unused)
    acc = torch.zeros(7, batch, **f64)  # complete cycles: w C, w L, w tx, w at, w, w^2, L
    u = torch.empty(batch, **f64)
    ids = None  # the environments still stepping, once some have stopped (None: all)
    tau = torch.zeros(batch, dtype=torch.int32, device=run.dev)
    N1 = game.N - 1
    t, simulated, cycles, limit = 0, 0, 0, (burn_in + run.steps) * 1000 + 10**6
    while tau.numel():
        B = tau.shape[0]
        # (draw overwrites its state argument: the scheduling tau is replaced right after)
        j = out.draw(tau.clamp(max=N1) if closed else tau, u[:B].uniform_(0.0, out.K, generator=gen))
        row = table.index_select(0, j)
        arrival = j & 1
        if closed:
            row[:, 0] += loop.step(arrival, gen)
            tau = (tau + 1) * (1 - arrival)
            cyc.addcmul_(row, loop.measuring.to(torch.float64).unsqueeze(1))
            ends = arrival.bool() & loop.measuring
        else:
            tau = row[:, 4].to(torch.int32)
            cyc += row
            ends = arrival
        end = ends.nonzero().squeeze(1)
        if end.numel():
            done = cyc.index_select(0, end).T
            wt = torch.exp(done[2])
            at = torch.floor(done[1] / _PACK)
            acc.index_add_(1, end if ids is None else ids.index_select(0, end), torch.stack(
                [done[0] * wt, done[3] * wt, (done[1] - _PACK * at) * wt, at * wt, wt, wt * wt, done[3]]))
            cycles += end.numel()
            cyc.index_fill_(0, end, 0.0)
        t += 1
        simulated += B
        if closed and t >= burn_in:
            loop.measuring |= arrival.bool()  # a cycle starts after the first arrival past the burn-in
        if t >= burn_in + run.steps:  # no new cycle: an environment stops when its cycle ends
            keep = ~ends & loop.measuring if closed else ends == 0
            if not bool(keep.all()):  # step on only the environments still in a cycle
                ids = (torch.arange(batch, device=run.dev) if ids is None else ids)[keep]
                tau, cyc = tau[keep], cyc[keep]
                if closed:
                    loop.keep(keep)
            if t > limit:  # pragma: no cover - the tilted arrival probability keeps cycles short
                raise RuntimeError("importance sampling: cycles did not end")
    acc = dict(zip(("Y", "X", "tx", "at", "w", "w2", "len"), acc))
    return acc, simulated, cycles, int(acc["len"].sum())
