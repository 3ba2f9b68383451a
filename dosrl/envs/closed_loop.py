"""``NetworkedControlEnv``: the whole partially observed game of Section 3, simulated.

Per step ``k`` (state: plant ``x_k``, sensor estimate ``xs_k``, the controller's prediction
``xbar_k = A xhat_{k-1} + B u_{k-1}`` and the true holding time ``tau_{k-1}``):

1. the players choose ``(nu_k, a_k)`` from ``min(tau_{k-1}, N - 1)`` (the truncated policy;
   forced at ``N - 1`` as in G^N);
2. the packet arrives with probability ``success[nu, a]`` (eq. attack);
3. the controller's estimate is ``xs_k`` on arrival, else ``xbar_k`` (Proposition 1), and it
   applies ``u_k = -F_k xhat_k`` (steady ``F``, or the time-varying gains of eq. siter);
4. the stage cost ``x'Wx + u'Uu + c_s nu - c_a a`` is paid;
5. the plant moves, ``x_{k+1} = A x_k + B u_k + w_k``, is measured, ``y = C x + v``, and the
   sensor's Kalman filter (steady, or transient from ``P0``) updates ``xs``.

The average cost per step is ``tr(S Q) + J~`` (docs/model.md; eq. long): the separation theorem is
checked by simulating this environment. Groups, actions and observations are those of
:class:`~dosrl.envs.SchedulingGameEnv` (so any policy runs in both unchanged); the controller
also observes its prediction ``("controller", "estimate")``.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Unbounded

from ..game import SchedulingGame
from ..network import NetworkGame
from ..system import LinearSystem, finite_horizon_riccati, kalman_posterior_sequence
from .scheduling import NetworkKernel, SchedulingGameEnv, SchedulingKernel

__all__ = ["NetworkedControlEnv", "ClosedLoopKernel", "PlantLoop", "NetworkLoopKernel"]


def _psd_sqrt(P: np.ndarray) -> np.ndarray:
    """A square root ``L`` with ``L L' = P`` that also works for singular ``P``."""
    vals, vecs = np.linalg.eigh(0.5 * (P + P.T))
    return vecs * np.sqrt(np.clip(vals, 0.0, None))


class PlantLoop:
    """One plant with its Kalman filter and LQG controller as pure tensor arithmetic (float64):
    everything of the closed loop but the channel."""

    def __init__(self, sys_: LinearSystem, device="cpu", horizon: int | None = None):
        to = dict(device=device, dtype=torch.float64)
        t = lambda a: torch.as_tensor(np.asarray(a), **to)  # noqa: E731
        self.n_x, self.n_u, self.n_y = sys_.n_x, sys_.B.shape[1], sys_.C.shape[0]
        self.At, self.Bt, self.Ct = t(sys_.A.T), t(sys_.B.T), t(sys_.C.T)
        self.W, self.U = t(sys_.W), t(sys_.U)
        self.chol_Q = t(np.linalg.cholesky(sys_.Q).T)
        self.chol_R = t(np.linalg.cholesky(sys_.R).T)
        self.P0 = sys_.P0 if sys_.P0 is not None else sys_.Pbar
        self.sqrt_P0 = t(_psd_sqrt(self.P0).T)
        self.horizon = horizon
        if horizon is None:
            self.F = t(sys_.F)[None]  # [1, m, n]
        else:
            _, F, _ = finite_horizon_riccati(sys_, int(horizon))
            self.F = t(F)
        if sys_.P0 is None:
            self.K = t(sys_.kalman_gain)[None]  # [1, n, p]
        else:
            # Gains of the transient filter: K_j from the prior of posterior P^s_j (j >= 0),
            # with P^s_0 = P0 the posterior the step-0 update starts from.
            T = 4096 if horizon is None else int(horizon) + 2
            Ps = kalman_posterior_sequence(sys_, sys_.P0, T)
            prior = np.einsum("ab,jbc,dc->jad", sys_.A, Ps, sys_.A) + sys_.Q
            S = np.einsum("ab,jbc,dc->jad", sys_.C, prior, sys_.C) + sys_.R
            self.K = t(np.einsum("jab,cb,jcd->jad", prior, sys_.C, np.linalg.inv(S)))

    def _gain(self, table: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        if table.shape[0] == 1:
            return table[0]
        return table[k.clamp(max=table.shape[0] - 1)]

    @staticmethod
    def _apply(M: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """``M v`` for a shared ``M`` ([a, b]) or per-sample ``M`` ([*B, a, b])."""
        if M.dim() == 2:
            return v @ M.T
        return (M @ v.unsqueeze(-1)).squeeze(-1)

    def initial_state(self, shape, gen: torch.Generator):
        """State at step 0 from the step -1 posterior (error covariance ``P0``, estimate 0)."""
        n, p = self.n_x, self.n_y
        dev = self.W.device
        z = torch.randn(*shape, n, generator=gen, device=dev, dtype=torch.float64)
        x_prev = z @ self.sqrt_P0
        w = torch.randn(*shape, n, generator=gen, device=dev, dtype=torch.float64) @ self.chol_Q
        v = torch.randn(*shape, p, generator=gen, device=dev, dtype=torch.float64) @ self.chol_R
        x = x_prev @ self.At + w
        y = x @ self.Ct + v
        K0 = self.K[0]
        xs = y @ K0.T  # prior mean 0: xs_0 = K_0 (y_0 - C 0)
        return x, xs, torch.zeros_like(x)

    def advance(self, x, xs, xbar, arrived, k, w_std, v_std):
        """The plant's step given whether its packet ``arrived``: the controller uses ``xs`` or
        its prediction ``xbar`` (Proposition 1), applies ``u = -F xhat`` and pays ``x'Wx + u'Uu``;
        the plant moves and the sensor's filter updates. ``w_std``, ``v_std``: standard normal
        draws. Returns ``(x_next, xs_next, next prediction, cost)``."""
        xhat = torch.where(arrived.unsqueeze(-1), xs, xbar)
        u = -self._apply(self._gain(self.F, k), xhat)
        cost = ((x @ self.W) * x).sum(-1) + ((u @ self.U) * u).sum(-1)
        drift = xhat @ self.At + u @ self.Bt  # A xhat + B u: the next prediction
        x_next = x @ self.At + u @ self.Bt + w_std @ self.chol_Q
        y_next = x_next @ self.Ct + v_std @ self.chol_R
        prior = xs @ self.At + u @ self.Bt
        K = self._gain(self.K, k + 1)
        xs_next = prior + self._apply(K, y_next - prior @ self.Ct)
        return x_next, xs_next, drift, cost


class ClosedLoopKernel(PlantLoop):
    """Plant, filter, channel and LQG controller as pure tensor arithmetic (float64)."""

    def __init__(self, game: SchedulingGame, device="cpu", horizon: int | None = None):
        if game.system is None:
            raise ValueError("the closed loop needs the game's system")
        super().__init__(game.system, device, horizon)
        self.sched = SchedulingKernel(game, device)
        self.N = game.N

    def step(self, x, xs, xbar, tau, k, a_c, a_a, u_arr, w_std, v_std):
        """One closed-loop step; ``w_std``, ``v_std`` are standard normal draws."""
        tau_obs = tau.clamp(max=self.N - 1)
        a_c, a_a = self.sched.enforce(tau_obs, a_c, a_a)
        idx = a_c * self.sched.n_attacker + a_a
        arrived = u_arr < self.sched.success[idx]
        x_next, xs_next, drift, cost = self.advance(x, xs, xbar, arrived, k, w_std, v_std)
        cost = cost + self.sched.action_cost[idx]
        tau_next = torch.where(arrived, 0, tau + 1)
        return x_next, xs_next, drift, tau_next, cost, arrived, a_c, a_a


class NetworkLoopKernel:
    """The closed loops of a network game's K plants on one channel: each plant its own filter,
    channel and controller; the channel's arrivals per link from :class:`NetworkKernel`. The
    holding times are not capped (the policies read ``min(tau_k, N - 1)``)."""

    def __init__(self, game: NetworkGame, device="cpu"):
        self.sched = NetworkKernel(game, device)
        self.plants = [PlantLoop(p, device) for p in game.plants]
        self.N, self.K = game.N, game.K

    def initial_state(self, shape, gen: torch.Generator):
        return [p.initial_state(shape, gen) for p in self.plants]

    def step(self, loops, tau, k, a_c, a_a, gen: torch.Generator):
        """One step of every plant; ``loops`` is ``[(x, xs, xbar)]`` per plant, ``tau [*B, K]`` the
        true holding times. Returns ``(loops_next, tau_next, cost, arrived [*B, K])``."""
        shape, dev = tau.shape[:-1], tau.device
        idx = a_c * self.sched.n_attacker + a_a
        u = torch.rand(*shape, self.K, generator=gen, device=dev, dtype=torch.float64)
        arrived = u < self.sched.success[idx]
        cost = self.sched.action_cost[idx].clone()
        out = []
        for j, (plant, (x, xs, xbar)) in enumerate(zip(self.plants, loops)):
            w = torch.randn(*shape, plant.n_x, generator=gen, device=dev, dtype=torch.float64)
            v = torch.randn(*shape, plant.n_y, generator=gen, device=dev, dtype=torch.float64)
            x, xs, xbar, c = plant.advance(x, xs, xbar, arrived[..., j], k, w, v)
            cost += c
            out.append((x, xs, xbar))
        return out, torch.where(arrived, 0, tau + 1), cost, arrived

    def state_index(self, tau: torch.Tensor) -> torch.Tensor:
        """The row-major state the policies read: every holding time capped at ``N - 1``."""
        return self.sched.index(tau.clamp(max=self.N - 1))


class NetworkedControlEnv(SchedulingGameEnv):
    """The closed loop of plant, Kalman filter, lossy channel, attacker and LQG controller.

    On a network game (:class:`~dosrl.network.NetworkGame`) it runs K such loops on one channel,
    each with its own filter and controller: the hidden states are ``x_k`` and
    ``sensor_estimate_k``, the controller's predictions ``("controller", "estimate_k")``, and
    ``true_tau`` is the uncapped holding-time vector (``*B x K``). Its average cost is
    ``sum_k tr(S_k Q_k) + J~`` (separation, plant by plant: docs/networks.md)."""

    def __init__(self, game: SchedulingGame | NetworkGame, batch_size=(), device="cpu", seed: int | None = None,
                 initial_distribution=None, horizon: int | None = None):
        self.horizon = horizon
        self.network = isinstance(game, NetworkGame)
        if self.network and horizon is not None:
            raise ValueError("a network game's closed loop is stationary (no horizon)")
        super().__init__(game, batch_size=batch_size, device=device, seed=seed,
                         initial_distribution=initial_distribution)
        self.loop = (NetworkLoopKernel(game, device=self.device) if self.network
                     else ClosedLoopKernel(game, device=self.device, horizon=horizon))

    def _plant_keys(self) -> list[tuple]:
        """Per plant: the keys of its state, sensor estimate and the controller's prediction."""
        if not self.network:
            return [("x", "sensor_estimate", ("controller", "estimate"))]
        return [(f"x_{j}", f"sensor_estimate_{j}", ("controller", f"estimate_{j}")) for j in range(self.game.K)]

    def _make_specs(self) -> None:
        super()._make_specs()
        B, d = self.batch_size, self.device
        dims = [p.n_x for p in self.game.plants] if self.network else [self.game.system.n_x]
        self.observation_spec["true_tau"] = Unbounded(shape=(*B, self.game.K) if self.network else B,
                                                      dtype=torch.int64, device=d)
        self.observation_spec["step"] = Unbounded(shape=B, dtype=torch.int64, device=d)
        # Hidden plant and sensor state: carried in the tensordict so that _step stays pure.
        for n, keys in zip(dims, self._plant_keys()):
            for key in keys:
                self.observation_spec[key] = Unbounded(shape=(*B, n), dtype=torch.float64, device=d)

    def _closed_observe(self, loops, tau, k, cost, arrived) -> TensorDict:
        state = self.loop.state_index(tau) if self.network else tau.clamp(max=self.game.N - 1)
        td = self._observe(state, cost, arrived)
        td.set("true_tau", tau)
        td.set("step", k)
        for (x, xs, xbar), (kx, kxs, kbar) in zip(loops, self._plant_keys()):
            td.set(kx, x)
            td.set(kxs, xs)
            td.set(kbar, xbar)
        return td

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        B = self.batch_size
        loops = self.loop.initial_state(B, self.rng) if self.network else [self.loop.initial_state(B, self.rng)]
        state = self._initial_tau(B)
        tau = self.kernel.taus(state) if self.network else state
        k = torch.zeros(B, dtype=torch.int64, device=self.device)
        if tensordict is not None and "_reset" in tensordict.keys():
            keep = ~tensordict.get("_reset").reshape(B)
            kk = keep.unsqueeze(-1)
            loops = [tuple(torch.where(kk, tensordict.get(key), v) for key, v in zip(keys, lp))
                     for keys, lp in zip(self._plant_keys(), loops)]
            tau = torch.where(kk if self.network else keep, tensordict.get("true_tau"), tau)
            k = torch.where(keep, tensordict.get("step"), k)
        zeros = torch.zeros(B, dtype=torch.float64, device=self.device)
        arrived = torch.zeros(tau.shape, dtype=torch.bool, device=self.device)
        td = self._closed_observe(loops, tau, k, zeros, arrived)
        return td.update(self.done_spec.zero())

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        B = self.batch_size
        gen, dev = self.rng, self.device
        k = tensordict.get("step")
        a_c, a_a = tensordict.get(("controller", "action")), tensordict.get(("attacker", "action"))
        loops = [tuple(tensordict.get(key) for key in keys) for keys in self._plant_keys()]
        if self.network:
            loops, tau, cost, arrived = self.loop.step(loops, tensordict.get("true_tau"), k, a_c, a_a, gen)
        else:
            u = torch.rand(B, generator=gen, device=dev, dtype=torch.float64)
            w = torch.randn(*B, self.loop.n_x, generator=gen, device=dev, dtype=torch.float64)
            v = torch.randn(*B, self.loop.n_y, generator=gen, device=dev, dtype=torch.float64)
            x, xs, xbar, tau, cost, arrived, _, _ = self.loop.step(*loops[0], tensordict.get("true_tau"), k,
                                                                   a_c, a_a, u, w, v)
            loops = [(x, xs, xbar)]
        out = self._closed_observe(loops, tau, k + 1, cost, arrived)
        out.set(("controller", "reward"), -cost.unsqueeze(-1))
        out.set(("attacker", "reward"), cost.unsqueeze(-1))
        return out.update(self.done_spec.zero())
