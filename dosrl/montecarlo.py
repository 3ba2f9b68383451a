"""Monte Carlo evaluation of a tabular policy pair on either environment, with exact predictions.

Two methods sample the same law:

* ``method="kernel"`` calls the environments' own step kernels
  (:class:`~dosrl.envs.SchedulingKernel`, :class:`~dosrl.envs.ClosedLoopKernel`) on raw
  tensors: three uniforms per step (controller, attacker, channel);
* ``method="fused"`` (the default, 3-5x faster) draws each step's whole outcome — controller
  action, attacker action and arrival — with one uniform by Walker's alias method over the
  per-state joint law ``pi_c(i | s) pi_a(j | s) P(arrival | i, j)`` (forced actions at
  ``N - 1`` included), and for the closed loop with steady gains applies the plant, filter and
  controller update as one block-linear map given the arrival.

The tests check the two against each other and against the exact predictions. ``T`` steps are
spread over ``batch`` independent environments of ``ceil(T / batch)`` steps each.

Start-up bias: the holding time starts from the pair's exact stationary law, so the scheduling
game needs no burn-in; the closed loop additionally discards ``burn_in`` steps while the plant
and the estimation errors settle. Each environment's time average is then an unbiased batch
mean, the environments are independent, and the standard error is that of the batch means.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import asdict, dataclass

import numpy as np
import torch

from . import checks
from .envs import ClosedLoopKernel, SchedulingKernel
from .errors import ConfigError
from .evaluate import evaluate_pair, rare_state_share, untruncated_value
from .game import SchedulingGame
from .policies import cdf_table, inverse_cdf

__all__ = ["MCResult", "monte_carlo", "DEFAULT_BURN_IN"]

DEFAULT_BURN_IN = {"scheduling": 0, "closed_loop": 200}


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
    reliable: bool  # rare_state_share <= 1%: the standard error can be trusted
    method: str  # the sampling method that ran: fused | kernel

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

    def __init__(self, game: SchedulingGame, controller: np.ndarray, attacker: np.ndarray, device):
        x, y = controller.copy(), attacker.copy()
        if game.forced is not None:
            x[-1], y[-1] = np.eye(game.n_controller)[game.forced[0]], np.eye(game.n_attacker)[game.forced[1]]
        n, N = game.n_attacker, game.N
        p = game.success
        joint = np.einsum("si,sj->sij", x, y)
        law = np.stack([joint * (1.0 - p), joint * p], axis=-1).reshape(N, -1)  # outcome o = (i, j, arr)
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
    method: str = "fused",
) -> MCResult:
    """Average cost of ``(controller, attacker)`` over ``T`` steps on ``env`` (scheduling | closed_loop)."""
    checks.choice("eval.env", env, sorted(DEFAULT_BURN_IN))
    T, batch = checks.integer("eval.T", T), checks.integer("eval.batch", batch)
    burn_in = checks.integer("eval.burn_in", burn_in, 0, allow_none=True)
    checks.choice("eval.method", method, ["fused", "kernel"])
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
    rare = rare_state_share(game, controller, attacker, measured, ev=exact)
    untrunc = untruncated_value(game, controller, attacker, ev=exact)
    if env == "closed_loop":
        untrunc += game.system.lqg_constant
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
    )
