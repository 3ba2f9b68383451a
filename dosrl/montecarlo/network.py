"""Network games (``game=network``): the environments' own kernels on the product state space."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import torch

from ..envs import NetworkKernel, NetworkLoopKernel
from ..errors import ConfigError
from ..network import NetworkGame
from ..policies import cdf_table, inverse_cdf
from .common import Budget, MCResult, batch_mean, build_result

__all__ = ["network_monte_carlo"]


def network_monte_carlo(game: NetworkGame, controller: np.ndarray, attacker: np.ndarray, *, env: str = "scheduling",
                        T: int = 1_000_000, batch: int = 10_000, seed: int = 0, burn_in: int | None = None,
                        device: str = "cpu") -> MCResult:
    """Average cost of a stationary pair ``[N^K, k]`` of a network game over ``T`` steps, with the
    exact prediction: ``J~`` on ``scheduling`` (:class:`~dosrl.envs.NetworkKernel`), ``sum_k
    tr(S_k Q_k) + J~`` on ``closed_loop`` (:class:`~dosrl.envs.NetworkLoopKernel`, holding times
    uncapped). Environments start from the pair's exact stationary law (the closed loop then
    discards ``burn_in`` steps while the plants settle); the standard error is that of the
    independent environments' batch means. Rates are per link; ``as_dict()`` gives
    :data:`~dosrl.montecarlo.common.NETWORK_KEYS`."""
    run = Budget.check(env, T, batch, burn_in, seed, device)
    if env == "scheduling":  # the exact stationary start leaves nothing to settle
        run = dataclasses.replace(run, burn_in=0)
    x, y = np.asarray(controller, dtype=np.float64), np.asarray(attacker, dtype=np.float64)
    if x.shape != (game.n_states, game.n_controller) or y.shape != (game.n_states, game.n_attacker):
        raise ConfigError(f"the policies must be [{game.n_states}, {game.n_controller}] and [{game.n_states}, "
                          f"{game.n_attacker}] for this network game, got {list(x.shape)} and {list(y.shape)}")
    t0 = time.perf_counter()
    value = game.evaluate_pair(x, y).value
    rates = game.link_rates(x, y)
    lqg = float(sum(p.lqg_constant for p in game.plants)) if env == "closed_loop" else 0.0
    total, tx, jam = _steps(game, x, y, run, rates["stationary"])
    avg, stderr = batch_mean(total, run)
    seconds = time.perf_counter() - t0
    n = run.measured
    return build_result(
        run, avg_cost=avg, stderr=stderr, rates=((tx / n).tolist(), (jam / n).tolist()), exact_value=value,
        lqg_constant=lqg, N=game.N, steps=n, simulated_steps=run.simulated, seconds=seconds, method="kernel",
        K=game.K, state_shape=list(game.state_shape), p_transmit_exact=rates["p_transmit"],
        p_attack_exact=rates["p_attack"],
    )


def _steps(game: NetworkGame, x: np.ndarray, y: np.ndarray, run: Budget, stationary):
    """Per-environment cost totals and per-link transmission and jamming counts over the
    measured steps, from the stationary law's states."""
    dev, gen, batch = run.dev, run.gen, run.batch
    cdf_c = cdf_table(torch.as_tensor(x, device=dev))
    cdf_a = cdf_table(torch.as_tensor(y, device=dev))
    state = torch.multinomial(torch.as_tensor(stationary, device=dev), batch, replacement=True, generator=gen)
    total = torch.zeros(batch, dtype=torch.float64, device=dev)
    tx = torch.zeros(game.K, dtype=torch.float64, device=dev)
    jam = torch.zeros(game.K, dtype=torch.float64, device=dev)
    T_c = torch.as_tensor(game.transmits(), dtype=torch.float64, device=dev)
    J_a = torch.as_tensor(game.jams(), dtype=torch.float64, device=dev)
    if run.env == "scheduling":
        kernel = NetworkKernel(game, dev)
    else:
        loop = NetworkLoopKernel(game, dev)
        loops = loop.initial_state((batch,), gen)
        tau = loop.sched.taus(state)
        k = torch.zeros(batch, dtype=torch.int64, device=dev)
    for t in range(run.burn_in + run.steps):
        u = torch.rand(2, batch, generator=gen, device=dev, dtype=torch.float64)
        a_c, a_a = inverse_cdf(cdf_c, state, u[0]), inverse_cdf(cdf_a, state, u[1])
        if run.env == "scheduling":
            draws = torch.rand(batch, game.K, generator=gen, device=dev, dtype=torch.float64)
            state, cost, _ = kernel.step(state, a_c, a_a, draws)
        else:
            loops, tau, cost, _ = loop.step(loops, tau, k, a_c, a_a, gen)
            k = k + 1
            state = loop.state_index(tau)
        if t >= run.burn_in:
            total += cost
            tx += T_c[a_c].sum(0)
            jam += J_a[a_a].sum(0)
    return total, tx, jam
