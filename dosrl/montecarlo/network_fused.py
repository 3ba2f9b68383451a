"""A network game's plain estimator, fused (``method="fused"``): no Python loop per plant or link.

Each step of every environment takes one row of three cumulative tables and one uniform per
table: the controller's action from ``cdf_c[s]`` (``[S, m]``), the attacker's from ``cdf_a[s]``
(``[S, n]``), and the arrival set from ``cdf_o[i n + j]`` (``[m n, R]``: the links are
independent given the pair, so this is the product law of ``outcome_probs``). The next capped
state is one gather from ``next[s R + r]``. All the uniforms of a chunk of steps are drawn at
once.

On the closed loop every plant runs in error coordinates (docs/evaluation.md, "Networks"): the
filter error ``eps_k = x_k - xs_k`` and the controller's error ``e_k = x_k - xhat_k``,
``eps+ = (I - K C)(A eps + w) - K v``, ``e+ = A e + w``, ``e = eps`` on arrival; the K plants are
one block-diagonal linear map, and the step's plant cost is the separated ``e'Me + w'Sw``
(it differs from ``x'Wx + u'Uu`` by a telescoping term and a martingale increment, both of zero
mean; its expectation at holding time ``tau`` is ``tr(M f^tau(Pbar)) + tr(S Q)``). The true
holding times are never capped there: ``e`` grows through ``A`` for as long as a link fails.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla
import torch

from ..envs import PlantLoop
from ..network import NetworkGame
from .common import SINGLE_THREAD_BATCH, Budget, step_threads

__all__ = ["SINGLE_THREAD_BATCH", "ErrorLoops", "NetworkTables", "chunk_steps", "chunks", "link_patterns",
           "network_fused", "plant_blocks", "step_threads", "tilted_outcomes"]

_CHUNK = 2_000_000  # uniforms (and normals) drawn per call: chunk steps x batch
def _cumulative(p: np.ndarray, dev) -> torch.Tensor:
    c = np.cumsum(p, axis=-1)
    c[..., -1] = np.inf  # every u < 1 falls inside the row, whatever the rounding
    return torch.as_tensor(np.ascontiguousarray(c), dtype=torch.float64, device=dev)


def _draw(cdf: torch.Tensor, row: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """The index ``i`` with ``cdf[row, i-1] <= u < cdf[row, i]`` (zero-probability entries are skipped)."""
    return (cdf.index_select(0, row) <= u.unsqueeze(1)).sum(1)


def link_patterns(game: NetworkGame, depth: int) -> np.ndarray:
    """``[S]``: the bitmask of the links whose holding time is at least ``depth`` (the tilted ones)."""
    return ((game.taus() >= depth) * (1 << np.arange(game.K))).sum(1)


def tilted_outcomes(game: NetworkGame, tilt: float) -> np.ndarray:
    """``[2^K, m, n, R]``: the arrival sets' law given the pair, the links of pattern ``P`` (a
    bitmask) arriving with probability ``tilt`` times their own (pattern 0: the game's law)."""
    K = game.K
    arrive = ((game.arrival_sets[:, None] >> np.arange(K)) & 1).astype(bool)  # [R, K]
    scale = np.where(((np.arange(2 ** K)[:, None] >> np.arange(K)) & 1).astype(bool), tilt, 1.0)  # [P, K]
    p = scale[:, None, None, :] * game.link_success[None]  # [P, m, n, K]
    return np.prod(np.where(arrive[None, None, None], p[..., None, :], 1.0 - p[..., None, :]), axis=-1)


class NetworkTables:
    """The pair's tables on a network game's (capped) product states, for the fused and the
    importance-sampled estimators. ``tilt`` scales the arrival probability of every link whose
    holding time is at least ``depth`` (1: the game's channel); ``log_lr`` is the log likelihood
    ratio of each (pattern, pair, arrival set)."""

    def __init__(self, game: NetworkGame, x: np.ndarray, y: np.ndarray, dev, tilt: float = 1.0, depth: int = 0):
        self.S, self.m, self.n = game.n_states, game.n_controller, game.n_attacker
        arrive = ((game.arrival_sets[:, None] >> np.arange(game.K)) & 1).astype(bool)  # [R, K]
        self.R = arrive.shape[0]
        self.cdf_c, self.cdf_a = _cumulative(x, dev), _cumulative(y, dev)
        if tilt == 1.0:  # one pattern: the game's own law
            drawn = game.outcome_probs.reshape(1, -1, self.R)
            self.pattern = None
        else:
            drawn = tilted_outcomes(game, tilt).reshape(2 ** game.K, -1, self.R)
            self.pattern = torch.as_tensor(link_patterns(game, depth) * self.m * self.n, device=dev)
        true = game.outcome_probs.reshape(1, -1, self.R)
        self.cdf_o = _cumulative(drawn.reshape(-1, self.R), dev)
        with np.errstate(divide="ignore", invalid="ignore"):
            self.log_lr = torch.as_tensor(np.where(drawn > 0, np.log(true) - np.log(drawn), 0.0).reshape(-1),
                                          dtype=torch.float64, device=dev)
        self.arrive = torch.as_tensor(arrive, device=dev)
        # the next capped state of (s, r), without the [S, R, K] array: grown index minus the arrivals' parts
        tau = game.taus()
        grown = np.minimum(tau + 1, game.N - 1)
        strides = game.N ** np.arange(game.K - 1, -1, -1)
        nxt = (grown @ strides)[:, None] - (grown * strides) @ arrive.T.astype(np.int64)
        self.next = torch.as_tensor(nxt.reshape(-1), dtype=torch.int64, device=dev)
        self.state_cost = torch.as_tensor(game.state_cost, dtype=torch.float64, device=dev)
        self.action_cost = torch.as_tensor(game.action_cost.reshape(-1), dtype=torch.float64, device=dev)
        self.transmits, self.jams = game.transmits(), game.jams()

    def step(self, s: torch.Tensor, u: torch.Tensor):
        """One step from states ``s`` with uniforms ``u [3, B]``: ``(pair i n + j, arrival set,
        next state, outcome row)``, the row indexing :attr:`log_lr` (``row * R + r``)."""
        i = _draw(self.cdf_c, s, u[0]).clamp_(max=self.m - 1)
        j = _draw(self.cdf_a, s, u[1]).clamp_(max=self.n - 1)
        pair = i * self.n + j
        row = pair if self.pattern is None else pair + self.pattern.index_select(0, s)
        r = _draw(self.cdf_o, row, u[2]).clamp_(max=self.R - 1)
        return pair, r, self.next.index_select(0, s * self.R + r), row

    def rates(self, pairs: torch.Tensor, steps: float) -> tuple[list[float], list[float]]:
        """Per-link transmission and jamming shares from the counts of each action pair."""
        c = pairs.double().cpu().numpy().reshape(self.m, self.n)
        return ((c.sum(1) @ self.transmits) / steps).tolist(), ((c.sum(0) @ self.jams) / steps).tolist()


def plant_blocks(game: NetworkGame, dev):
    """The K plants' error coordinates as block-diagonal linear maps.

    The states are ``eps = [eps_1..eps_K]`` and ``e = [e_1..e_K]`` (``sum n_k`` each), the noise
    ``[w_1, v_1, .., w_K, v_K]`` standard normal (``sum n_k + p_k``): ``eps' = eps Ge + noise He``,
    ``w = noise Wt``, ``e' = e A' + w``. Returns ``Ge``, ``He``, ``At`` (block ``A_k'``), ``Wt``,
    the block-diagonal ``M`` and ``S``, and the link of each coordinate."""
    ge, he, at, w_sel, Ms, Ss, link_of = [], [], [], [], [], [], []
    for k, sys_ in enumerate(game.plants):
        A, K, C = sys_.A, sys_.kalman_gain, sys_.C
        n = sys_.n_x
        LQt, LRt = np.linalg.cholesky(sys_.Q).T, np.linalg.cholesky(sys_.R).T
        IKC = np.eye(n) - K @ C
        ge.append((IKC @ A).T)
        at.append(A.T)
        he.append(np.vstack([LQt @ IKC.T, -LRt @ K.T]))  # [n + p, n]
        w_sel.append(np.vstack([LQt, np.zeros((C.shape[0], n))]))
        Ms.append(sys_.M)
        Ss.append(sys_.S)
        link_of += [k] * n

    def t(blocks):
        return torch.as_tensor(np.ascontiguousarray(sla.block_diag(*blocks)), dtype=torch.float64, device=dev)

    return t(ge), t(he), t(at), t(w_sel), t(Ms), t(Ss), np.array(link_of)


class ErrorLoops:
    """The K plants of every environment in error coordinates (:func:`plant_blocks`), started
    from each plant's own initial state (:class:`~dosrl.envs.PlantLoop`). ``eps`` and ``e`` are
    kept as separate contiguous tensors: a matrix product of a strided view runs far slower."""

    def __init__(self, game: NetworkGame, tables: NetworkTables, batch: int, gen: torch.Generator, dev):
        self.Ge, self.He, self.At, self.Wt, self.M, self.S, link_of = plant_blocks(game, dev)
        self.n_noise = self.He.shape[0]
        # per arrival set: 1 on the coordinates of the links that arrive
        self.emask = tables.arrive[:, torch.as_tensor(link_of, device=dev)].to(torch.float64)
        eps, e = [], []
        for sys_ in game.plants:
            x, xs, xbar = PlantLoop(sys_, dev).initial_state((batch,), gen)
            eps.append(x - xs)
            e.append(x - xbar)
        self.eps, self.e = torch.cat(eps, dim=1).contiguous(), torch.cat(e, dim=1).contiguous()

    def step(self, r: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """Apply the arrival sets ``r`` and one step of every plant; the step's separated plant cost."""
        e, eps = self.e, self.eps
        e.addcmul_(self.emask.index_select(0, r), eps - e)
        w = noise @ self.Wt
        cost = ((e @ self.M) * e).sum(1) + ((w @ self.S) * w).sum(1)
        self.eps = torch.addmm(noise @ self.He, eps, self.Ge)
        self.e = torch.addmm(w, e, self.At)
        return cost

    def keep(self, keep: torch.Tensor) -> None:
        self.e, self.eps = self.e[keep], self.eps[keep]


def chunk_steps(run: Budget, width: int) -> int:
    """Steps per chunk of draws: about :data:`_CHUNK` numbers of ``width`` per environment."""
    return max(1, _CHUNK // max(run.batch * width, 1))


def chunks(run: Budget, total: int, width: int, per: int, normal: bool = False):
    """Random draws for ``total`` steps of ``run.batch`` environments, ``per`` steps at a time:
    ``[steps, width, B]`` uniforms, or ``[steps, B, width]`` standard normals."""
    done = 0
    while done < total:
        k = min(per, total - done)
        if normal:
            yield torch.randn(k, run.batch, width, generator=run.gen, device=run.dev, dtype=torch.float32).double()
        else:
            yield torch.rand(k, width, run.batch, generator=run.gen, device=run.dev, dtype=torch.float64)
        done += k


def network_fused(game: NetworkGame, x: np.ndarray, y: np.ndarray, run: Budget, state: torch.Tensor):
    """Per-environment cost totals over the measured steps and the per-link rates, from the
    capped states ``state``; on the closed loop the plant cost is the separated one (module doc)."""
    tab = NetworkTables(game, x, y, run.dev)
    total = torch.zeros(run.batch, dtype=torch.float64, device=run.dev)
    pairs = torch.zeros(tab.m * tab.n, dtype=torch.int64, device=run.dev)
    closed = run.env == "closed_loop"
    loops = ErrorLoops(game, tab, run.batch, run.gen, run.dev) if closed else None
    steps = run.burn_in + run.steps
    per = chunk_steps(run, 3 + (loops.n_noise if closed else 0))
    noises = chunks(run, steps, loops.n_noise, per, normal=True) if closed else None
    s, t = state, 0
    with step_threads(run.batch):
        for us in chunks(run, steps, 3, per):
            zs = next(noises) if closed else None
            for c in range(us.shape[0]):
                pair, r, s, _ = tab.step(s, us[c])
                cost = tab.action_cost.index_select(0, pair)
                cost += loops.step(r, zs[c]) if closed else tab.state_cost.index_select(0, s)
                if t >= run.burn_in:
                    total += cost
                    pairs += torch.bincount(pair, minlength=pairs.numel())
                t += 1
    return total, tab.rates(pairs, run.measured)
