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
from ..system import finite_horizon_riccati, kalman_posterior_sequence
from .scheduling import SchedulingGameEnv, SchedulingKernel

__all__ = ["NetworkedControlEnv", "ClosedLoopKernel"]


def _psd_sqrt(P: np.ndarray) -> np.ndarray:
    """A square root ``L`` with ``L L' = P`` that also works for singular ``P``."""
    vals, vecs = np.linalg.eigh(0.5 * (P + P.T))
    return vecs * np.sqrt(np.clip(vals, 0.0, None))


class ClosedLoopKernel:
    """Plant, filter, channel and LQG controller as pure tensor arithmetic (float64)."""

    def __init__(self, game: SchedulingGame, device="cpu", horizon: int | None = None):
        sys_ = game.system
        if sys_ is None:
            raise ValueError("the closed loop needs the game's system")
        self.sched = SchedulingKernel(game, device)
        to = dict(device=device, dtype=torch.float64)
        t = lambda a: torch.as_tensor(np.asarray(a), **to)  # noqa: E731
        self.N = game.N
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

    def step(self, x, xs, xbar, tau, k, a_c, a_a, u_arr, w_std, v_std):
        """One closed-loop step; ``w_std``, ``v_std`` are standard normal draws."""
        tau_obs = tau.clamp(max=self.N - 1)
        a_c, a_a = self.sched.enforce(tau_obs, a_c, a_a)
        idx = a_c * self.sched.n_attacker + a_a
        arrived = u_arr < self.sched.success[idx]
        xhat = torch.where(arrived.unsqueeze(-1), xs, xbar)
        u = -self._apply(self._gain(self.F, k), xhat)
        cost = ((x @ self.W) * x).sum(-1) + ((u @ self.U) * u).sum(-1) + self.sched.action_cost[idx]
        drift = xhat @ self.At + u @ self.Bt  # A xhat + B u: the next prediction
        x_next = x @ self.At + u @ self.Bt + w_std @ self.chol_Q
        y_next = x_next @ self.Ct + v_std @ self.chol_R
        prior = xs @ self.At + u @ self.Bt
        K = self._gain(self.K, k + 1)
        xs_next = prior + self._apply(K, y_next - prior @ self.Ct)
        tau_next = torch.where(arrived, 0, tau + 1)
        return x_next, xs_next, drift, tau_next, cost, arrived, a_c, a_a


class NetworkedControlEnv(SchedulingGameEnv):
    """The closed loop of plant, Kalman filter, lossy channel, attacker and LQG controller."""

    def __init__(self, game: SchedulingGame, batch_size=(), device="cpu", seed: int | None = None,
                 initial_distribution=None, horizon: int | None = None):
        self.horizon = horizon
        super().__init__(game, batch_size=batch_size, device=device, seed=seed,
                         initial_distribution=initial_distribution)
        self.loop = ClosedLoopKernel(game, device=self.device, horizon=horizon)

    def _make_specs(self) -> None:
        super()._make_specs()
        n = self.game.system.n_x
        B, d = self.batch_size, self.device
        self.observation_spec["controller", "estimate"] = Unbounded(shape=(*B, n), dtype=torch.float64, device=d)
        self.observation_spec["true_tau"] = Unbounded(shape=B, dtype=torch.int64, device=d)
        self.observation_spec["step"] = Unbounded(shape=B, dtype=torch.int64, device=d)
        # Hidden plant and sensor state: carried in the tensordict so that _step stays pure.
        for key in ("x", "sensor_estimate"):
            self.observation_spec[key] = Unbounded(shape=(*B, n), dtype=torch.float64, device=d)

    def _closed_observe(self, x, xs, xbar, tau, k, cost, arrived) -> TensorDict:
        td = self._observe(tau.clamp(max=self.game.N - 1), cost, arrived)
        td.set(("controller", "estimate"), xbar)
        td.set("true_tau", tau)
        td.set("step", k)
        td.set("x", x)
        td.set("sensor_estimate", xs)
        return td

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        B = self.batch_size
        x, xs, xbar = self.loop.initial_state(B, self.rng)
        tau = self._initial_tau(B)
        k = torch.zeros(B, dtype=torch.int64, device=self.device)
        if tensordict is not None and "_reset" in tensordict.keys():
            keep = ~tensordict.get("_reset").reshape(B)
            kk = keep.unsqueeze(-1)
            x = torch.where(kk, tensordict.get("x"), x)
            xs = torch.where(kk, tensordict.get("sensor_estimate"), xs)
            xbar = torch.where(kk, tensordict.get(("controller", "estimate")), xbar)
            tau = torch.where(keep, tensordict.get("true_tau"), tau)
            k = torch.where(keep, tensordict.get("step"), k)
        zeros = torch.zeros(B, dtype=torch.float64, device=self.device)
        td = self._closed_observe(x, xs, xbar, tau, k, zeros, torch.zeros(B, dtype=torch.bool, device=self.device))
        return td.update(self.done_spec.zero())

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        B = self.batch_size
        gen, dev = self.rng, self.device
        u = torch.rand(B, generator=gen, device=dev, dtype=torch.float64)
        w = torch.randn(*B, self.loop.n_x, generator=gen, device=dev, dtype=torch.float64)
        v = torch.randn(*B, self.loop.n_y, generator=gen, device=dev, dtype=torch.float64)
        k = tensordict.get("step")
        x, xs, xbar, tau, cost, arrived, _, _ = self.loop.step(
            tensordict.get("x"), tensordict.get("sensor_estimate"), tensordict.get(("controller", "estimate")),
            tensordict.get("true_tau"), k,
            tensordict.get(("controller", "action")), tensordict.get(("attacker", "action")), u, w, v,
        )
        out = self._closed_observe(x, xs, xbar, tau, k + 1, cost, arrived)
        out.set(("controller", "reward"), -cost.unsqueeze(-1))
        out.set(("attacker", "reward"), cost.unsqueeze(-1))
        return out.update(self.done_spec.zero())
