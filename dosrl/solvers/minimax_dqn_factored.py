"""Factored minimax-Q (``solver=minimax_dqn``, ``solver.algorithm = factored``, the default).

The learner estimates the game's factored law from the transitions it has observed and nothing
else (:class:`FactoredModel`): which links' packets arrived (link ``k`` arrived when its holding
time went to 0) in every joint action ``(i, j)``, pooled over the states, since in this family the
arrival law depends on the actions alone; and the stage cost as ``a(i, j) + sum_k g_k(tau_k')``,
fitted by least squares on running sums. Its value function is an additive class of embedding
tables, one per link (``K = 1``) or one per pair of links (``K >= 2``), fitted by weighted
backfitting where the returned pair goes (its stationary law under the estimate, with a uniform
floor). Every target is an exact expectation under the estimate, so the sampling noise is
averaged over the whole run, not over a buffer. A held-out share of the transitions estimates a
second model; the pair the learner returns is the iterate with the smallest Bellman residual
under it (model-free: no exact quantity). The design and its measurements:
``docs/learners/minimax_dqn.md`` (section "The factored algorithm").
"""

from __future__ import annotations

import math

import numpy as np
import torch

from .. import matrix_game
from ..errors import ConfigError
from .learning import SamplingLearner, exploring_restarts, forced_from_masks, memory_bytes, sample_actions

__all__ = ["FactoredModel", "FactoredMinimaxQ", "PairwiseValue", "check_stage_size", "BYTES_PER_CELL"]

# the stage matrices of every state (float64) and the batched stage solver's working set, plus the
# successor table [S, 2^K]: what one sweep holds at once
BYTES_PER_CELL = 8 * 16
MAX_LINKS = 12
# each sweep moves V half-way to T V - rho: the aperiodicity transform of relative value
# iteration, same fixed point. Undamped, chains that cycle through the holding times (no
# transmission below a threshold) converge at ~0.99 per sweep (thousands of sweeps at N = 12);
# damped by 1/2, in ~100
DAMPING = 0.5
MIN_SWEEPS = 4  # arrival patterns are counted densely: 2^K of them per joint action


def check_stage_size(S: int, m: int, n: int, K: int) -> None:
    """Refuse, with its size, a game whose per-state stage solve would not fit in half of this
    machine's memory (every sweep solves the stage game of every state)."""
    need, have = S * (m * n * BYTES_PER_CELL + 8 * 2 ** min(K, MAX_LINKS)), memory_bytes()
    if K > MAX_LINKS or need > have // 2:
        raise ConfigError(f"solver=minimax_dqn, solver.algorithm = factored: its per-state stage solve over "
                          f"{S:,} states x {m} x {n} actions (K = {K} links) needs about {need / 2**30:.1f} GiB, "
                          f"more than half of this machine's {have / 2**30:.1f} GiB"
                          + (f" (and at most {MAX_LINKS} links)" if K > MAX_LINKS else ""))


class FactoredModel:
    """Running statistics of observed transitions: arrival-pattern counts per joint action and the
    sufficient statistics of the additive cost fit. Nothing enters but :meth:`observe`'s
    transitions."""

    def __init__(self, K: int, N: int, cells: int, device):
        self.K, self.N, self.C = K, N, cells
        z = dict(dtype=torch.float64, device=device)
        self.counts = torch.zeros(cells, 2 ** K, **z)  # [cell, arrival pattern]
        self.n_cell, self.s_cell = torch.zeros(cells, **z), torch.zeros(cells, **z)
        self.n_link, self.s_link = torch.zeros(K, N, **z), torch.zeros(K, N, **z)
        self.cross = torch.zeros(cells, K, N, **z)  # co-occurrences of a cell and tau_k' = t
        self.pairs = torch.zeros(K, K, N, N, **z) if K > 1 else None  # of tau_k' = t and tau_l' = u
        self.bits = 2 ** torch.arange(K, device=device)
        self.links = torch.arange(K, device=device)

    def observe(self, taus: torch.Tensor, cell: torch.Tensor, taus_next: torch.Tensor, cost: torch.Tensor) -> None:
        """Add transitions ``(taus [B, K], cell [B]) -> (taus_next [B, K], cost [B])``. A link's
        holding time must go to 0 (arrival) or to ``min(tau + 1, N - 1)``: the form the factored
        law assumes, checked on every transition."""
        arrived = taus_next == 0
        if not bool((arrived | (taus_next == (taus + 1).clamp(max=self.N - 1))).all()):
            raise ValueError("solver.algorithm = factored: a sampled holding time neither reset to 0 nor grew by "
                             "one; this environment's law is not of the factored form (use solver.algorithm = fitted)")
        pattern = (arrived.long() * self.bits).sum(-1)
        self.counts.view(-1).index_add_(0, cell * 2 ** self.K + pattern, torch.ones_like(cost))
        self.n_cell.index_add_(0, cell, torch.ones_like(cost))
        self.s_cell.index_add_(0, cell, cost)
        flat = (self.links * self.N + taus_next).reshape(-1)  # [B K] into [K N]
        ones = torch.ones_like(flat, dtype=torch.float64)
        self.n_link.view(-1).index_add_(0, flat, ones)
        self.s_link.view(-1).index_add_(0, flat, cost.repeat_interleave(self.K))
        self.cross.view(-1).index_add_(0, (cell.unsqueeze(-1) * self.K * self.N + flat.view(-1, self.K)).reshape(-1),
                                       ones)
        if self.pairs is not None:
            for k in range(self.K):
                for m in range(self.K):
                    if k != m:
                        idx = ((k * self.K + m) * self.N + taus_next[:, k]) * self.N + taus_next[:, m]
                        self.pairs.view(-1).index_add_(0, idx, torch.ones_like(cost))

    @property
    def samples(self) -> int:
        return int(self.n_cell.sum())

    def arrival_law(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The arrival patterns seen and their estimated law per cell, ``(patterns [R], q [C, R])``;
        a cell never played takes the pooled law of all cells."""
        seen = torch.nonzero(self.counts.sum(0)).squeeze(-1)
        if seen.numel() == 0:
            return torch.zeros(1, dtype=torch.int64, device=self.counts.device), torch.ones_like(self.n_cell)[:, None]
        c = self.counts[:, seen]
        pooled = c.sum(0) / c.sum()
        tot = c.sum(1, keepdim=True)
        return seen, torch.where(tot > 0, c / tot.clamp(min=1.0), pooled)

    def costs(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Least-squares ``a [C]`` and ``g [K, N]`` of ``cost = a(cell) + sum_k g_k(tau_k')`` on
        every transition seen; holding times never seen are interpolated linearly between those
        seen (extrapolated by the last slope), cells never played take the mean of those played."""
        K, N, C = self.K, self.N, self.C
        if self.samples == 0:
            return torch.zeros(C, dtype=torch.float64), torch.zeros(K, N, dtype=torch.float64)
        nl, sl = self.n_link.reshape(-1), self.s_link.reshape(-1)
        cross = self.cross.reshape(C, K * N)
        if K == 1:  # the link block is diagonal: eliminate it (Schur complement), solve for a
            inv = torch.where(nl > 0, 1.0 / nl.clamp(min=1e-300), 0.0)
            A = torch.diag(self.n_cell) - (cross * inv) @ cross.T
            b = self.s_cell - cross @ (inv * sl)
            a = torch.linalg.lstsq(A, b.unsqueeze(-1), driver="gelsd").solution.squeeze(-1)
            g = (inv * (sl - cross.T @ a)).view(K, N)
        else:
            B = torch.diag(nl) + self.pairs.permute(0, 2, 1, 3).reshape(K * N, K * N)
            M = torch.cat([torch.cat([torch.diag(self.n_cell), cross], 1), torch.cat([cross.T, B], 1)], 0)
            sol = torch.linalg.lstsq(M, torch.cat([self.s_cell, sl]).unsqueeze(-1), driver="gelsd").solution
            a, g = sol[:C, 0], sol[C:, 0].view(K, N)
        played = self.n_cell > 0
        a = torch.where(played, a, a[played].mean() if bool(played.any()) else 0.0)
        seen = self.n_link > 0
        t = np.arange(N, dtype=np.float64)
        g_np, seen_np = g.cpu().numpy(), seen.cpu().numpy()
        for k in range(K):
            ts = t[seen_np[k]]
            if ts.size == 0:
                g_np[k] = 0.0
                continue
            gk = np.interp(t, ts, g_np[k, seen_np[k]])
            if ts.size >= 2:  # beyond the deepest seen: the last slope, not a flat cost
                slope = (g_np[k, int(ts[-1])] - g_np[k, int(ts[-2])]) / (ts[-1] - ts[-2])
                gk = np.where(t > ts[-1], g_np[k, int(ts[-1])] + slope * (t - ts[-1]), gk)
            g_np[k] = gk
        return a, torch.as_tensor(g_np, dtype=torch.float64, device=a.device)

    def state_dict(self) -> dict:
        out = {k: getattr(self, k).cpu().clone() for k in ("counts", "n_cell", "s_cell", "n_link", "s_link", "cross")}
        out["pairs"] = None if self.pairs is None else self.pairs.cpu().clone()
        return out

    def load_state_dict(self, state: dict) -> None:
        for k, v in state.items():
            if v is not None:
                getattr(self, k).copy_(v)


class PairwiseValue:
    """``V(s) = sum_b E_b[index_b(s)]``: one embedding table per link (``K = 1``) or per pair of
    links (``K >= 2``, indexed by ``(tau_k, tau_l)``), fitted by weighted backfitting (block
    coordinate least squares, exact per block). With ``K <= 2`` the class holds every function
    of the state; past that it is the per-link-plus-pairwise class, which matches a game whose
    links interact through the shared channel and jammer."""

    def __init__(self, taus: torch.Tensor, N: int):
        S, K = taus.shape
        if K == 1:
            self.index = [taus[:, 0]]
        else:
            self.index = [taus[:, k] * N + taus[:, m] for k in range(K) for m in range(k + 1, K)]
        self.size = N if K == 1 else N * N
        self.tables = [torch.zeros(self.size, dtype=torch.float64, device=taus.device) for _ in self.index]
        self.exact = K <= 2

    def __call__(self) -> torch.Tensor:
        return sum(t[i] for t, i in zip(self.tables, self.index))

    def anchor(self) -> None:
        """Shift the function so that ``V(0) = 0`` (every state reads one entry of each table)."""
        self.tables[0] = self.tables[0] - sum(float(t[i[0]]) for t, i in zip(self.tables, self.index))

    def fit(self, target: torch.Tensor, weight: torch.Tensor, cycles: int) -> None:
        if self.exact:  # one table holds every function: the fit is the target itself
            idx = self.index[0]
            self.tables[0] = torch.zeros_like(self.tables[0]).index_copy_(0, idx, target)
            return
        fit = self()
        for _ in range(cycles):
            for b, (t, i) in enumerate(zip(self.tables, self.index)):
                r = target - fit + t[i]
                w = torch.zeros(self.size, dtype=torch.float64, device=target.device).index_add_(0, i, weight)
                num = torch.zeros_like(w).index_add_(0, i, weight * r)
                new = torch.where(w > 0, num / w.clamp(min=1e-300), t)
                fit = fit + new[i] - t[i]
                self.tables[b] = new


class FactoredMinimaxQ(SamplingLearner):
    """The learner, built from the environment alone (its model-free transition sampler)."""

    algorithm = "factored"

    def __init__(self, env, settings, device, coding):
        """``coding(state_shape, device)``: the per-link coding of the state index
        (:class:`~dosrl.solvers.minimax_dqn.StateCoding`, which the fitted algorithm reads too)."""
        S, m, n = self._setup(env, settings, device)
        s = self.settings
        self.forced = forced_from_masks(*self.sampler.masks())
        K = len(self.state_shape)
        check_stage_size(S, m, n, K)
        self.coding = coding(self.state_shape, self.device)
        self.K, self.N = K, self.coding.N
        self.all_taus = self.coding.taus(torch.arange(S, device=self.device)).view(S, K)
        self.model = FactoredModel(K, self.N, m * n, self.device)
        self.held_out = FactoredModel(K, self.N, m * n, self.device)
        self.value = PairwiseValue(self.all_taus, self.N)
        self.best_tables = [t.clone() for t in self.value.tables]
        self.best_residual = math.inf
        self.tau = torch.randint(0, S, (s.n_envs,), generator=self.gen, device=self.device)
        self.x = torch.full((S, m), 1.0 / m, dtype=torch.float64, device=self.device)
        self.y = torch.full((S, n), 1.0 / n, dtype=torch.float64, device=self.device)
        self.weight = torch.full((S,), 1.0 / S, dtype=torch.float64, device=self.device)
        self.mu = self.weight.clone()
        self.rho = float("nan")
        self.Q = None
        self.grad_steps = 0  # backfitting cycles (the training loop reports them as gradient steps)
        self.target_updates = 0  # refreshes: model estimate, sweeps, the best-pair choice
        self.next_refresh = s.solve_every
        self.last_residual = float("nan")

    # -- the estimate's Bellman operator ---------------------------------------------------------
    def _successors(self, patterns: torch.Tensor) -> torch.Tensor:
        """``[S, R]``: the state each arrival pattern leads to from every state."""
        grown = (self.all_taus + 1).clamp(max=self.N - 1)
        arrive = (patterns.unsqueeze(-1) >> torch.arange(self.K, device=self.device)) & 1  # [R, K]
        nxt = torch.where(arrive.bool().unsqueeze(0), 0, grown.unsqueeze(1))  # [S, R, K]
        return (nxt * self.coding.strides).sum(-1)

    def operator(self, model: FactoredModel):
        """``Q(V) [S, m, n]`` under ``model``: ``a(i, j) + sum_r q(r | i, j) (g + V)(s'(s, r))``,
        with ``eta`` on the value (the discounted variant)."""
        patterns, q = model.arrival_law()
        a, g = model.costs()
        nxt = self._successors(patterns)
        state_cost = g[torch.arange(self.K, device=self.device), self.all_taus].sum(-1)  # [S]
        _, m, n = self.shape

        def apply(V: torch.Tensor) -> torch.Tensor:
            return (a + (state_cost + self.eta * V)[nxt] @ q.T).view(-1, m, n)

        return apply, nxt, q

    def _stationary(self, nxt: torch.Tensor, q: torch.Tensor, x: torch.Tensor, y: torch.Tensor,
                    steps: int = 200) -> torch.Tensor:
        """The pair's stationary law under the estimate by power iteration from the last one."""
        _, m, n = self.shape
        P = torch.einsum("si,sj,ijr->sr", x, y, q.view(m, n, -1))  # [S, R]
        mu = self.weight.clone()
        flat = nxt.reshape(-1)
        for _ in range(steps):
            mu = torch.zeros_like(mu).index_add_(0, flat, (mu.unsqueeze(-1) * P).reshape(-1))
        return mu / mu.sum()

    def refresh(self) -> None:
        """Sweeps of relative value iteration projected on the value class, under the model
        estimated from every transition so far, weighted where the pair goes; then the best-pair
        rule on the held-out transitions."""
        s = self.settings
        S = self.shape[0]
        apply, nxt, q = self.operator(self.model)
        V = self.value()
        for _ in range(self.sweeps_per_refresh):
            Vq, x, y = matrix_game.solve_stage(apply(V), self.forced)
            rho = float(self.weight @ (Vq - V))
            self.value.fit(V + DAMPING * (Vq - rho - V), self.weight, s.backfit_cycles)
            self.value.anchor()  # relative values: V(0) = 0 pins the level (and the discounted variant's)
            self.grad_steps += s.backfit_cycles if not self.value.exact else 1
            V_new = self.value()
            step = V_new - V
            V = V_new
            # the iterate has settled (for the classes that hold every function: span(T V - V) is this)
            if float(step.max() - step.min()) <= s.tolerance * max(abs(rho), 1e-12):
                break
        self.x, self.y, self.rho = x, y, rho
        self.mu = mu = self._stationary(nxt, q, x, y)
        self.weight = (1.0 - s.uniform_weight) * mu + s.uniform_weight / S
        self._choose_best()
        self.target_updates += 1

    @property
    def sweeps_per_refresh(self) -> int:
        """``solver.sweeps``, or fewer on a large state space: at most about one stage solve per
        env step sampled since the last refresh (``solve_every / S`` sweeps, at least
        ``MIN_SWEEPS``), so that solving does not starve sampling; the sweeps carry on from
        where the last refresh left ``V``."""
        return max(MIN_SWEEPS, min(self.settings.sweeps, self.settings.solve_every // self.shape[0]))

    def held_out_residual(self, tables: list[torch.Tensor]) -> float:
        """The Bellman residual of the value ``tables`` under the model of the held-out
        transitions alone: ``sum_s mu(s) |T V - V - rho| / |rho|``, ``mu`` the pair's stationary
        law under the estimate, ``rho`` the level it weighs (a model-free criterion: samples
        only, never the exact game)."""
        if self.held_out.samples == 0:
            return math.inf
        apply, _, _ = self.operator(self.held_out)
        V = sum(t[i] for t, i in zip(tables, self.value.index))
        diff = matrix_game.solve_stage(apply(V), self.forced)[0] - V
        rho = float(self.mu @ diff)
        return float(self.mu @ (diff - rho).abs()) / max(abs(rho), 1e-12)

    def _choose_best(self) -> None:
        """Keep the current iterate or the best kept one, whichever has the smaller held-out
        residual under the held-out model as it stands now."""
        now = self.held_out_residual(self.value.tables)
        best = self.held_out_residual(self.best_tables) if self.best_residual < math.inf else math.inf
        self.last_residual = now
        if now <= best or not math.isfinite(best):
            self.best_tables, self.best_residual = [t.clone() for t in self.value.tables], now
            self._returned = (self.x, self.y)
        else:
            self.best_residual = best
            apply, _, _ = self.operator(self.model)
            V = sum(t[i] for t, i in zip(self.best_tables, self.value.index))
            _, bx, by = matrix_game.solve_stage(apply(V), self.forced)
            self._returned = (bx, by)

    # -- the Learner protocol --------------------------------------------------------------------
    def returned_pair(self) -> tuple[torch.Tensor, torch.Tensor]:
        return getattr(self, "_returned", (self.x, self.y))

    def policy(self) -> tuple[np.ndarray, np.ndarray]:
        if self.target_updates == 0 and self.model.samples > 0:
            # a run shorter than solve_every has no solved iterate yet: solve once on what it saw
            # (else it would return its initial pair and a NaN estimate)
            self.refresh()
        x, y = self.returned_pair()
        return x.cpu().numpy().copy(), y.cpu().numpy().copy()

    def tables(self):
        x, y = self.returned_pair()
        return None, x, y

    def stage_values(self) -> np.ndarray:
        apply, _, _ = self.operator(self.model)
        V = sum(t[i] for t, i in zip(self.best_tables, self.value.index))
        return (apply(V) - (self.rho if math.isfinite(self.rho) else 0.0)).cpu().numpy()

    @property
    def value_estimate(self) -> float:
        """The level ``rho`` of the last sweep: ``J~``, or ``(1 - eta) V_eta`` (discounted)."""
        return self.rho

    def diagnostics(self) -> dict:
        return {"train/value_estimate": self.rho, "train/epsilon": self.epsilon(),
                "train/held_out_residual": self.last_residual, "train/best_residual": self.best_residual,
                "train/refreshes": float(self.target_updates), "train/samples": float(self.model.samples)}

    def update(self) -> None:
        s = self.settings
        S, m, n = self.shape
        eps = self.epsilon()
        tau = self.tau
        rows = torch.arange(tau.shape[0], device=self.device)  # the strategies of the states in play only
        a_c, a_a = sample_actions(self.x[tau], rows, eps, self.gen), sample_actions(self.y[tau], rows, eps, self.gen)
        tau_next, cost, a_c, a_a = self.sampler.step(tau, a_c, a_a)
        cell = a_c * n + a_a
        taus, taus_next = self.all_taus[tau], self.all_taus[tau_next]
        held = torch.rand(tau.shape, generator=self.gen, device=self.device, dtype=torch.float64) < s.holdout
        self.model.observe(taus[~held], cell[~held], taus_next[~held], cost[~held])
        self.held_out.observe(taus[held], cell[held], taus_next[held], cost[held])
        self.tau, _ = exploring_restarts(tau_next, s.reset_prob, S, self.gen)
        self.env_steps += tau.shape[0]
        if self.env_steps >= self.next_refresh:
            self.next_refresh = (self.env_steps // s.solve_every + 1) * s.solve_every
            self.refresh()

    # -- checkpoints -----------------------------------------------------------------------------
    def state_dict(self) -> dict:
        x, y = self.returned_pair()
        return {"algorithm": self.algorithm, "model": self.model.state_dict(), "held_out": self.held_out.state_dict(),
                "tables": [t.cpu().clone() for t in self.value.tables],
                "best_tables": [t.cpu().clone() for t in self.best_tables],
                "behaviour": (self.x.cpu().clone(), self.y.cpu().clone()),
                "returned": (x.cpu().clone(), y.cpu().clone()), "weight": self.weight.cpu().clone(),
                "mu": self.mu.cpu().clone(),
                "rho": self.rho, "best_residual": self.best_residual, "last_residual": self.last_residual,
                "grad_steps": self.grad_steps, "target_updates": self.target_updates,
                "next_refresh": self.next_refresh, **self.common_state()}

    def load_state_dict(self, state: dict) -> None:
        if state.get("algorithm", "fitted") != self.algorithm:
            raise ValueError(f"this minimax-DQN state was learned by solver.algorithm = "
                             f"{state.get('algorithm', 'fitted')}, not {self.algorithm}")
        self.restore_common_state(state, "minimax-DQN")
        self.model.load_state_dict(state["model"])
        self.held_out.load_state_dict(state["held_out"])
        to = lambda t: t.to(self.device, torch.float64)  # noqa: E731
        self.value.tables = [to(t) for t in state["tables"]]
        self.best_tables = [to(t) for t in state["best_tables"]]
        self.x, self.y = (to(t) for t in state["behaviour"])
        self._returned = tuple(to(t) for t in state["returned"])
        self.weight, self.mu = to(state["weight"]), to(state["mu"])
        for k in ("rho", "best_residual", "last_residual"):
            setattr(self, k, float(state[k]))
        for k in ("grad_steps", "target_updates", "next_refresh"):
            setattr(self, k, int(state[k]))
