"""Monte Carlo evaluation of a tabular policy pair on either environment, with exact predictions.

Three methods sample the same law:

* ``method="kernel"`` calls the environments' own step kernels
  (:class:`~dosrl.envs.SchedulingKernel`, :class:`~dosrl.envs.ClosedLoopKernel`) on raw
  tensors: three uniforms per step (controller, attacker, channel);
* ``method="fused"`` (3-5x faster) draws each step's whole outcome — controller action,
  attacker action and arrival — with one uniform by Walker's alias method over the per-state
  joint law ``pi_c(i | s) pi_a(j | s) P(arrival | i, j)`` (forced actions at ``N - 1``
  included), and for the closed loop with steady gains applies the plant, filter and controller
  update as one block-linear map given the arrival;
* ``method="importance"``: regenerative importance sampling (:func:`_importance`). The holding
  time returns to 0 at every arrival, so the average cost is (expected cost of a cycle) /
  (expected cycle length). Cycles are simulated with the arrival probabilities scaled by a
  ``tilt`` in (0, 1] (long outages, which carry the heavy tail's cost, become likely), each
  weighted by its likelihood ratio; only the channel's draws change. The tilt minimises the
  estimator's exact asymptotic variance (:func:`importance_variance`, :func:`choose_tilt`).

``method="auto"`` (the default) runs ``importance`` where the plain estimator is unreliable (its
rare-state share is over 1%, or it would need ten times the steps of the best tilt for the same
standard error), else ``fused``.

The tests check the methods against each other and against the exact predictions. ``T`` steps
are spread over ``batch`` independent environments of ``ceil(T / batch)`` steps each.

Start-up bias: the plain methods draw the holding time from the pair's exact stationary law, so
the scheduling game needs no burn-in; the closed loop additionally discards ``burn_in`` steps
while the plant and the estimation errors settle. Each environment's time average is then an
unbiased batch mean, the environments are independent, and the standard error is that of the
batch means. Importance sampling starts every environment at a cycle's start and lets the cycle
in progress at ``T`` finish; its standard error is the ratio estimator's (delta method) over the
independent environments.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import asdict, dataclass

import numpy as np
import torch

from .. import checks
from ..envs import ClosedLoopKernel, NetworkKernel, NetworkLoopKernel, SchedulingKernel
from ..errors import ConfigError
from ..evaluate import evaluate_pair, rare_state_share, untruncated_value
from ..game import SchedulingGame
from ..network import NetworkGame
from ..policies import cdf_table, inverse_cdf

__all__ = ["MCResult", "monte_carlo", "network_monte_carlo", "importance_variance", "choose_tilt", "DEFAULT_BURN_IN",
           "METHODS"]

METHODS = ("auto", "importance", "fused", "kernel")

DEFAULT_BURN_IN = {"scheduling": 0, "closed_loop": 200}
_PACK = 2.0**26  # transmissions + _PACK * attacks of a cycle, exact in float64 for cycles < 2^26 steps


@dataclass
class MCResult:
    avg_cost: float
    stderr: float
    p_transmit: float
    p_attack: float
    predicted_cost: float
    steps: int  # measured steps (burn-in excluded)
    simulated_steps: int
    seconds: float
    steps_per_s: float  # simulated steps per second
    env: str
    batch: int
    burn_in: int
    rare_state_share: float  # share of J~ from states expected < 30 visits in T steps
    predicted_cost_untruncated: float  # what an uncapped holding time costs (closed loop)
    reliable: bool  # the standard error can be trusted (plain: rare_state_share <= 1%; importance: ess >= 1000)
    method: str  # the sampling method that ran: importance | fused | kernel
    # importance sampling only (None otherwise): the channel's tilt, Kish's effective sample size
    # of the cycles' weights, the number of complete cycles, and the standard error the exact
    # second moments predict for this budget
    requested_method: str = ""  # eval.method as given (auto: the method above is its choice)
    tilt: float | None = None
    ess: float | None = None
    cycles: int | None = None
    predicted_stderr: float | None = None

    def as_dict(self) -> dict:
        return asdict(self)


def _cdf(policy: np.ndarray, device) -> torch.Tensor:
    return cdf_table(torch.as_tensor(policy, dtype=torch.float64, device=device))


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


class _Outcomes:
    """The joint law of (controller action, attacker action, arrival) in every state."""

    def __init__(self, game: SchedulingGame, controller: np.ndarray, attacker: np.ndarray, device,
                 tilt: float = 1.0):
        joint = _joint(game, controller, attacker)
        n, N = game.n_attacker, game.N
        p = game.success
        q = tilt * p  # the channel the simulation draws from (tilt 1: the game's own)
        law = np.stack([joint * (1.0 - q), joint * q], axis=-1).reshape(N, -1)  # outcome o = (i, j, arr)
        self.K = law.shape[1]
        keep, alias = _alias_tables(law)
        base = np.arange(N)[:, None] * self.K
        t = lambda a, dt=torch.float64: torch.as_tensor(np.ascontiguousarray(a).reshape(-1), dtype=dt, device=device)  # noqa: E731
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
        c = counts.reshape(-1, self.K).sum(0).double().cpu().numpy()
        total = c.sum()
        return float(c[self.i_of != 0].sum() / total), float(c[self.j_of != 0].sum() / total)


def _joint(game: SchedulingGame, controller: np.ndarray, attacker: np.ndarray) -> np.ndarray:
    """``[N, m, n]``: the probability of each action pair in each state, forced pair included."""
    x, y = controller.copy(), attacker.copy()
    if game.forced is not None:
        x[-1], y[-1] = np.eye(game.n_controller)[game.forced[0]], np.eye(game.n_attacker)[game.forced[1]]
    return np.einsum("si,sj->sij", x, y)


def _linear_closed_loop(game: SchedulingGame, device):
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
    t = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float64, device=device)  # noqa: E731
    return t(G.T), t(H.T), t(Qc)


def _fused(game, controller, attacker, env, batch, steps, burn_in, tau, gen, dev):
    out = _Outcomes(game, controller, attacker, dev)
    total = torch.zeros(batch, dtype=torch.float64, device=dev)
    counts = torch.zeros(game.N * out.K, dtype=torch.int64, device=dev)
    u = torch.empty(batch, dtype=torch.float64, device=dev)
    tau = tau.to(torch.int32)
    if env == "scheduling":
        for t in range(burn_in + steps):
            j = out.draw(tau, u.uniform_(0.0, out.K, generator=gen))
            tau = out.next_state.index_select(0, j)
            if t >= burn_in:
                total += out.sched_cost.index_select(0, j)
                counts += torch.bincount(j, minlength=counts.numel())
        return total, out.rates(counts)
    sys_ = game.system
    n, p = sys_.n_x, sys_.C.shape[0]
    Gt, Ht, Qc = _linear_closed_loop(game, dev)
    loop = ClosedLoopKernel(game, dev)
    x, xs, xbar = loop.initial_state((batch,), gen)
    Z = torch.cat([x, xs, xbar], dim=1)
    N1 = game.N - 1
    for t in range(burn_in + steps):
        j = out.draw(tau.clamp(max=N1), u.uniform_(0.0, out.K, generator=gen))
        arrived = out.arrived.index_select(0, j)
        # xhat = xbar + arrived (xs - xbar) replaces xbar in place (Proposition 1)
        Z[:, 2 * n:].addcmul_(arrived.unsqueeze(1), Z[:, n:2 * n] - Z[:, 2 * n:])
        if t >= burn_in:
            total += ((Z @ Qc) * Z).sum(1) + out.action_cost.index_select(0, j)
            counts += torch.bincount(j, minlength=counts.numel())
        noise = torch.randn(batch, n + p, generator=gen, device=dev, dtype=torch.float32).to(torch.float64)
        Z = torch.addmm(noise @ Ht, Z, Gt)
        tau = (tau + 1) * (1 - arrived.to(torch.int32))
    return total, out.rates(counts)


# ------------------------------------------------------------------------------------------------
# Importance-sampled regenerative estimation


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
    joint = _joint(game, controller, attacker)[None]  # [1, N, m, n]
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


def _importance(game, controller, attacker, env, batch, steps, burn_in, tilt, gen, dev):
    """Regenerative importance sampling: every environment runs whole cycles (holding time 0 to
    the next arrival) under the tilted channel; new cycles start until ``steps`` steps, the one
    in progress then runs to its end (a stopping rule on the past, so no cycle-length bias).

    The scheduling game's stage cost is the environment's. The closed loop accounts each step's
    cost in its separated form ``e'Me + w'Sw`` plus the action costs (``e = x - xhat``, ``w``
    the process noise): it differs from ``x'Wx + u'Uu`` by ``x'Sx - x+'Sx+`` and a martingale
    increment, both of zero mean, and it depends on the past only through the sensor's filter
    error, which the channel does not touch. So each cycle is a regeneration of the cost the
    weights reweight, while the plant and its noise are simulated as usual.

    Returns per-environment sums over complete cycles (weighted cost ``Y``, weighted length
    ``X``, weighted transmissions and attacks, the weights' sum and sum of squares), the steps
    simulated, the number of complete cycles and the steps they hold.
    """
    out = _Outcomes(game, controller, attacker, dev, tilt=tilt)
    f64 = dict(dtype=torch.float64, device=dev)
    closed = env == "closed_loop"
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
    if closed:
        sys_ = game.system
        n, p = sys_.n_x, sys_.C.shape[0]
        Gt, Ht, _ = _linear_closed_loop(game, dev)
        M = torch.as_tensor(sys_.M, **f64)
        S = torch.as_tensor(sys_.S, **f64)
        LQt = torch.as_tensor(np.linalg.cholesky(sys_.Q).T, **f64)
        x, xs, xbar = ClosedLoopKernel(game, dev).initial_state((batch,), gen)
        Z = torch.cat([x, xs, xbar], dim=1)
        measuring = torch.zeros(batch, dtype=torch.bool, device=dev)  # from the first arrival after burn-in
    tau = torch.zeros(batch, dtype=torch.int32, device=dev)
    N1 = game.N - 1
    t, simulated, cycles, limit = 0, 0, 0, (burn_in + steps) * 1000 + 10**6
    while tau.numel():
        B = tau.shape[0]
        # (draw overwrites its state argument: the scheduling tau is replaced right after)
        j = out.draw(tau.clamp(max=N1) if closed else tau, u[:B].uniform_(0.0, out.K, generator=gen))
        row = table.index_select(0, j)
        arrival = j & 1
        if closed:
            arrived = arrival.to(torch.float64)
            Z[:, 2 * n:].addcmul_(arrived.unsqueeze(1), Z[:, n:2 * n] - Z[:, 2 * n:])
            noise = torch.randn(B, n + p, generator=gen, **f64)
            e = Z[:, :n] - Z[:, 2 * n:]
            w = noise[:, :n] @ LQt
            row[:, 0] += ((e @ M) * e).sum(1) + ((w @ S) * w).sum(1)
            Z = torch.addmm(noise @ Ht, Z, Gt)
            tau = (tau + 1) * (1 - arrival)
            cyc.addcmul_(row, measuring.to(torch.float64).unsqueeze(1))
            ends = arrival.bool() & measuring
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
            measuring |= arrival.bool()  # a cycle starts after the first arrival past the burn-in
        if t >= burn_in + steps:  # no new cycle: an environment stops when its cycle ends
            keep = ~ends & measuring if closed else ends == 0
            if not bool(keep.all()):  # step on only the environments still in a cycle
                ids = (torch.arange(batch, device=dev) if ids is None else ids)[keep]
                tau, cyc = tau[keep], cyc[keep]
                if closed:
                    Z, measuring = Z[keep], measuring[keep]
            if t > limit:  # pragma: no cover - the tilted arrival probability keeps cycles short
                raise RuntimeError("importance sampling: cycles did not end")
    acc = dict(zip(("Y", "X", "tx", "at", "w", "w2", "len"), acc))
    return acc, simulated, cycles, int(acc["len"].sum())


def monte_carlo(
    game: SchedulingGame,
    controller: np.ndarray,
    attacker: np.ndarray,
    *,
    env: str = "scheduling",
    T: int = 1_000_000,
    batch: int = 10_000,
    seed: int = 0,
    burn_in: int | None = None,
    start: str = "stationary",
    device: str = "cpu",
    method: str = "auto",
    tilt: float | None = None,
) -> MCResult:
    """Average cost of ``(controller, attacker)`` over ``T`` steps on ``env`` (scheduling | closed_loop).

    ``method``: ``auto`` (importance sampling where the plain estimator's tail diagnostic says
    it is unreliable, else ``fused``), ``importance`` (regenerative, channel tilted by ``tilt``,
    chosen to minimise the estimator's exact variance when None), ``fused`` or ``kernel``."""
    checks.choice("eval.env", env, sorted(DEFAULT_BURN_IN))
    T, batch = checks.integer("eval.T", T), checks.integer("eval.batch", batch)
    burn_in = checks.integer("eval.burn_in", burn_in, 0, allow_none=True)
    checks.choice("eval.method", method, list(METHODS))
    tilt = checks.number("eval.tilt", tilt, 0.0, 1.0, low_open=True, allow_none=True)
    if np.asarray(controller).ndim != 2:
        raise ConfigError("Monte Carlo evaluation takes stationary [N, k] policies; a time-varying (finite-horizon) "
                          "policy is evaluated exactly by python -m dosrl")
    controller, attacker = np.asarray(controller, dtype=np.float64), np.asarray(attacker, dtype=np.float64)
    exact = evaluate_pair(game, controller, attacker, eta=1.0)
    burn_in = DEFAULT_BURN_IN[env] if burn_in is None else int(burn_in)
    batch = min(int(batch), int(T))
    steps = math.ceil(int(T) / batch)
    gen = torch.Generator(device=device).manual_seed(int(seed))
    dev = torch.device(device)
    rare = rare_state_share(game, controller, attacker, steps * batch, ev=exact)
    untrunc = untruncated_value(game, controller, attacker, ev=exact)
    lqg = game.system.lqg_constant if env == "closed_loop" else 0.0
    transient = env == "closed_loop" and game.system.P0 is not None
    regenerative = exact.stationary[0] > 0  # the chain returns to holding time 0
    requested = method
    if method == "auto":
        # importance sampling where the plain estimator is unreliable: its rare-state share is
        # over 1%, or (exact second moments, tilt 1 being the plain estimator) it would need ten
        # times the steps for the standard error of the best tilt
        method = "fused"
        if regenerative and not transient:
            tilt = choose_tilt(game, controller, attacker, exact.value) if tilt is None else tilt
            var, _ = importance_variance(game, controller, attacker, exact.value, [1.0, tilt])
            if rare > 0.01 or var[0] > 10.0 * var[1]:
                method = "importance"
        if method != "importance":
            tilt = None
    if method == "importance":
        if transient:
            raise ConfigError("eval.method=importance runs the steady-state filter: the transient Kalman filter of "
                              "system.P0 needs eval.method=kernel")
        if not regenerative:
            raise ConfigError("eval.method=importance needs a pair whose holding time returns to 0: this one never "
                              "transmits successfully from some state on; use eval.method=fused")
        res = _importance_result(game, controller, attacker, env, T, batch, steps, burn_in, tilt, gen, dev,
                                 exact, rare, untrunc + lqg)
        res.requested_method = requested
        return res
    if tilt is not None:
        raise ConfigError(f"eval.tilt = {tilt} is a setting of eval.method=importance or auto (the method is "
                          f"{method}): leave it null")
    cdf_c, cdf_a = _cdf(controller, dev), _cdf(attacker, dev)

    if start == "stationary":
        mu = torch.as_tensor(exact.stationary, dtype=torch.float64, device=dev)
        tau = torch.multinomial(mu, batch, replacement=True, generator=gen)
    else:
        tau = torch.zeros(batch, dtype=torch.int64, device=dev)
    total = torch.zeros(batch, dtype=torch.float64, device=dev)
    n_tx = torch.zeros(batch, dtype=torch.int64, device=dev)
    n_at = torch.zeros(batch, dtype=torch.int64, device=dev)

    t0 = time.perf_counter()
    if method == "fused" and env == "closed_loop" and game.system.P0 is not None:
        # the fused closed loop applies the steady gains; a transient filter needs the kernels
        warnings.warn("eval.method=fused cannot run the transient Kalman filter of system.P0: running "
                      "eval.method=kernel instead (recorded as 'method' in eval.json)", stacklevel=2)
        method = "kernel"
    if method == "fused":
        total, (p_t, p_a) = _fused(game, controller, attacker, env, batch, steps, burn_in, tau, gen, dev)
        predicted = exact.value + (game.system.lqg_constant if env == "closed_loop" else 0.0)
    elif env == "scheduling":
        kern = SchedulingKernel(game, dev)
        predicted = exact.value
        for t in range(burn_in + steps):
            u = torch.rand(3, batch, generator=gen, device=dev, dtype=torch.float64)
            a_c, a_a = kern.enforce(tau, inverse_cdf(cdf_c, tau, u[0]), inverse_cdf(cdf_a, tau, u[1]))
            tau, cost, _ = kern.step(tau, a_c, a_a, u[2])
            if t >= burn_in:
                total += cost
                n_tx += a_c != 0
                n_at += a_a != 0
    else:
        loop = ClosedLoopKernel(game, dev)
        predicted = game.system.lqg_constant + exact.value
        x, xs, xbar = loop.initial_state((batch,), gen)
        k = torch.zeros(batch, dtype=torch.int64, device=dev)
        noise_dim = loop.n_x + loop.n_y
        for t in range(burn_in + steps):
            u = torch.rand(3, batch, generator=gen, device=dev, dtype=torch.float64)
            z = torch.randn(batch, noise_dim, generator=gen, device=dev, dtype=torch.float64)
            tau_obs = tau.clamp(max=game.N - 1)
            a_c, a_a = inverse_cdf(cdf_c, tau_obs, u[0]), inverse_cdf(cdf_a, tau_obs, u[1])
            x, xs, xbar, tau, cost, _, a_c, a_a = loop.step(
                x, xs, xbar, tau, k, a_c, a_a, u[2], z[:, : loop.n_x], z[:, loop.n_x:]
            )
            if t >= burn_in:
                total += cost
                n_tx += a_c != 0
                n_at += a_a != 0
    if method == "kernel":
        measured_ = steps * batch
        p_t, p_a = float(n_tx.sum()) / measured_, float(n_at.sum()) / measured_
    seconds = time.perf_counter() - t0
    means = total / steps
    avg = float(means.mean())
    stderr = float(means.std(unbiased=True) / math.sqrt(batch)) if batch > 1 else float("nan")
    measured = steps * batch
    untrunc += lqg
    if rare > 0.01:
        warnings.warn(
            f"{100 * rare:.1f}% of the exact value comes from holding times expected to be visited fewer than "
            f"30 times in {measured} steps: the Monte Carlo average will typically fall short of the prediction "
            "and its standard error understates the error (costs grow like rho(A)^(2 tau)); raise eval.T",
            stacklevel=2,
        )
    return MCResult(
        avg_cost=avg,
        stderr=stderr,
        p_transmit=p_t,
        p_attack=p_a,
        predicted_cost=float(predicted),
        steps=measured,
        simulated_steps=(burn_in + steps) * batch,
        seconds=seconds,
        steps_per_s=(burn_in + steps) * batch / max(seconds, 1e-12),
        env=env,
        batch=batch,
        burn_in=burn_in,
        rare_state_share=rare,
        predicted_cost_untruncated=float(untrunc),
        reliable=bool(rare <= 0.01),
        method=method,
        requested_method=requested,
    )


def _importance_result(game, controller, attacker, env, T, batch, steps, burn_in, tilt, gen, dev, exact, rare,
                       untrunc) -> MCResult:
    """Run :func:`_importance` and form the ratio estimate, its delta-method standard error
    over the independent environments, the rates and the effective sample size."""
    value = exact.value
    chosen = choose_tilt(game, controller, attacker, value) if tilt is None else float(tilt)
    var, length = importance_variance(game, controller, attacker, value, [chosen])
    if T < length[0]:
        raise ConfigError(f"eval.T = {T} is smaller than one cycle's expected length under the tilt "
                          f"({length[0]:.3g} steps at eval.tilt = {chosen:.3g}): raise eval.T")
    if not np.isfinite(var[0]):
        warnings.warn(f"eval.tilt = {chosen:.3g} gives the importance-sampling estimator an infinite variance on "
                      "this pair: its standard error cannot be trusted (leave eval.tilt null to choose one)",
                      stacklevel=3)
    t0 = time.perf_counter()
    acc, simulated, cycles, measured = _importance(game, controller, attacker, env, batch, steps, burn_in, chosen,
                                                   gen, dev)
    seconds = time.perf_counter() - t0
    Y, X = acc["Y"], acc["X"]
    total_x = float(X.sum())
    avg = float(Y.sum()) / total_x
    D = Y - avg * X  # per environment: independent replicates of the ratio's linearisation
    stderr = float(torch.sqrt((D * D).sum() / (batch * (batch - 1))) / (total_x / batch)) if batch > 1 else float("nan")
    w, w2 = float(acc["w"].sum()), float(acc["w2"].sum())
    ess = w * w / w2 if w2 > 0 else 0.0
    predicted = value + (game.system.lqg_constant if env == "closed_loop" else 0.0)
    return MCResult(
        avg_cost=avg,
        stderr=stderr,
        p_transmit=float(acc["tx"].sum()) / total_x,
        p_attack=float(acc["at"].sum()) / total_x,
        predicted_cost=float(predicted),
        steps=measured,
        simulated_steps=int(simulated),
        seconds=seconds,
        steps_per_s=simulated / max(seconds, 1e-12),
        env=env,
        batch=batch,
        burn_in=burn_in,
        rare_state_share=rare,
        predicted_cost_untruncated=float(untrunc),
        reliable=bool(np.isfinite(var[0]) and ess >= 1000),
        method="importance",
        tilt=chosen,
        ess=ess,
        cycles=cycles,
        predicted_stderr=float(np.sqrt(var[0] / max(steps * batch, 1))) if np.isfinite(var[0]) else None,
    )


# ------------------------------------------------------------------------------------------------
# Network games (game=network): the environments' own kernels on the product state space


def network_monte_carlo(game: NetworkGame, controller: np.ndarray, attacker: np.ndarray, *, env: str = "scheduling",
                        T: int = 1_000_000, batch: int = 10_000, seed: int = 0, burn_in: int | None = None,
                        device: str = "cpu") -> dict:
    """Average cost of a stationary pair ``[N^K, k]`` of a network game over ``T`` steps, with the
    exact prediction: ``J~`` on ``scheduling`` (:class:`~dosrl.envs.NetworkKernel`), ``sum_k
    tr(S_k Q_k) + J~`` on ``closed_loop`` (:class:`~dosrl.envs.NetworkLoopKernel`, holding times
    uncapped). Environments start from the pair's exact stationary law (the closed loop then
    discards ``burn_in`` steps while the plants settle); the standard error is that of the
    independent environments' batch means."""
    checks.choice("eval.env", env, sorted(DEFAULT_BURN_IN))
    T, batch = checks.integer("eval.T", T), checks.integer("eval.batch", batch)
    burn_in = checks.integer("eval.burn_in", burn_in, 0, allow_none=True)
    x, y = np.asarray(controller, dtype=np.float64), np.asarray(attacker, dtype=np.float64)
    if x.shape != (game.n_states, game.n_controller) or y.shape != (game.n_states, game.n_attacker):
        raise ConfigError(f"the policies must be [{game.n_states}, {game.n_controller}] and [{game.n_states}, "
                          f"{game.n_attacker}] for this network game, got {list(x.shape)} and {list(y.shape)}")
    t0 = time.perf_counter()
    value, _ = game.evaluate_pair(x, y)
    rates = game.link_rates(x, y)
    burn_in = DEFAULT_BURN_IN[env] if burn_in is None else int(burn_in)
    batch = min(batch, T)
    steps = math.ceil(T / batch)
    dev = torch.device(device)
    gen = torch.Generator(device=dev).manual_seed(int(seed))
    cdf_c = cdf_table(torch.as_tensor(x, device=dev))
    cdf_a = cdf_table(torch.as_tensor(y, device=dev))
    mu = torch.as_tensor(rates["stationary"], device=dev)
    state = torch.multinomial(mu, batch, replacement=True, generator=gen)
    lqg = float(sum(p.lqg_constant for p in game.plants)) if env == "closed_loop" else 0.0
    total = torch.zeros(batch, dtype=torch.float64, device=dev)
    tx = torch.zeros(game.K, dtype=torch.float64, device=dev)
    jam = torch.zeros(game.K, dtype=torch.float64, device=dev)
    T_c = torch.as_tensor(game.transmits(), dtype=torch.float64, device=dev)
    J_a = torch.as_tensor(game.jams(), dtype=torch.float64, device=dev)
    if env == "scheduling":
        kernel, burn_in = NetworkKernel(game, dev), 0
    else:
        loop = NetworkLoopKernel(game, dev)
        loops = loop.initial_state((batch,), gen)
        tau = loop.sched.taus(state)
        k = torch.zeros(batch, dtype=torch.int64, device=dev)
    for t in range(burn_in + steps):
        u = torch.rand(2, batch, generator=gen, device=dev, dtype=torch.float64)
        a_c, a_a = inverse_cdf(cdf_c, state, u[0]), inverse_cdf(cdf_a, state, u[1])
        if env == "scheduling":
            draws = torch.rand(batch, game.K, generator=gen, device=dev, dtype=torch.float64)
            state, cost, _ = kernel.step(state, a_c, a_a, draws)
        else:
            loops, tau, cost, _ = loop.step(loops, tau, k, a_c, a_a, gen)
            k = k + 1
            state = loop.state_index(tau)
        if t >= burn_in:
            total += cost
            tx += T_c[a_c].sum(0)
            jam += J_a[a_a].sum(0)
    means = total / steps
    avg = float(means.mean())
    stderr = float(means.std(unbiased=True) / math.sqrt(batch)) if batch > 1 else float("nan")
    predicted = lqg + value
    n = steps * batch
    seconds = time.perf_counter() - t0
    return {"env": env, "avg_cost": avg, "stderr": stderr, "predicted_cost": predicted, "exact_value": value,
            "lqg_constant": lqg, "z_score": (avg - predicted) / stderr if stderr > 0 else None,
            "p_transmit": (tx / n).tolist(), "p_attack": (jam / n).tolist(),
            "p_transmit_exact": rates["p_transmit"], "p_attack_exact": rates["p_attack"],
            "steps": n, "batch": batch, "burn_in": burn_in, "seed": int(seed), "seconds": seconds,
            "steps_per_s": (burn_in + steps) * batch / max(seconds, 1e-9), "method": "kernel", "N": game.N,
            "K": game.K, "state_shape": list(game.state_shape)}
