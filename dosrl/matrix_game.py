"""Batched zero-sum matrix games: rows minimise, columns maximise.

For a cost matrix ``Q`` (shape ``[..., m, n]``) the row player picks a mixed strategy ``x`` and
the column player ``y``; the value is ``min_x max_y x' Q y = max_y min_x x' Q y``. This is the
stage game of eq. (policy): ``Q(tau, nu, a)`` with the controller on the rows.

* :func:`solve_2x2` is an exact closed form, vectorised over any batch: pure saddle points
  first (ties resolved towards the lower action index), otherwise the unique completely mixed
  equilibrium.
* :func:`solve_lp` solves general ``m x n`` games exactly (to LP tolerance) with SciPy's HiGHS,
  one linear programme per game and per player.
* :func:`solve` dispatches: 2x2 -> closed form, one row or one column -> pure, else LP.
* :func:`solve_stage` solves the stage games of every state of G^N, with the forced pair of
  eq. prob_Q at ``N - 1``: the one stage-game solve of the exact solver and every learner.

All three return ``(value, x, y)`` as tensors of the input's dtype and device.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.optimize import linprog

__all__ = ["solve", "solve_2x2", "solve_lp", "solve_stage", "exploitability"]

_CHUNK = 16384


def solve_2x2(Q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Exact solution of a batch of 2x2 zero-sum games (rows minimise).

    A pure saddle point exists iff ``min_i max_j Q_ij == max_j min_i Q_ij``; both are exact
    floating-point min/max of entries, so the test needs no tolerance. Otherwise the game has a
    unique completely mixed equilibrium with ``x_0 = (d - c) / D``, ``y_0 = (d - b) / D`` and
    ``D = a - b - c + d`` (never zero without a saddle: ``a - b`` and ``c - d`` then have opposite
    signs). The mixed value is computed as ``b + y_0 (a - b)`` rather than ``(ad - bc) / D``,
    which overflows for the large costs of deep holding times.
    """
    if Q.shape[-2:] != (2, 2):
        raise ValueError(f"solve_2x2 needs matrices of shape [..., 2, 2], got {tuple(Q.shape)}")
    batch = Q.shape[:-2]
    flat = Q.reshape(-1, 2, 2)
    if flat.shape[0] > _CHUNK:
        # Cache-sized chunks: big temporaries would stream through main memory ~20 times.
        value = Q.new_empty(flat.shape[0])
        x, y = Q.new_empty(flat.shape[0], 2), Q.new_empty(flat.shape[0], 2)
        for lo in range(0, flat.shape[0], _CHUNK):
            sl = slice(lo, lo + _CHUNK)
            value[sl], x[sl], y[sl] = solve_2x2(flat[sl])
        return value.reshape(batch), x.reshape(*batch, 2), y.reshape(*batch, 2)
    # One transposing copy makes a, b, c, d contiguous: every later op then streams memory.
    a, b, c, d = Q.reshape(-1, 4).t().contiguous()
    row_max0, row_max1 = torch.maximum(a, b), torch.maximum(c, d)
    col_min0, col_min1 = torch.minimum(a, c), torch.minimum(b, d)
    minimax = torch.minimum(row_max0, row_max1)
    pure = torch.maximum(col_min0, col_min1) >= minimax
    ab, cd = a - b, c - d
    D = torch.where(pure, 1.0, ab - cd)
    x0 = torch.where(pure, (row_max0 <= row_max1).to(Q.dtype), (-cd / D).clamp_(0.0, 1.0))
    y0 = torch.where(pure, (col_min0 >= col_min1).to(Q.dtype), ((d - b) / D).clamp_(0.0, 1.0))
    # Mixed: the column player's y makes both rows pay alike, so v = y0 a + (1 - y0) b.
    value = torch.where(pure, minimax, torch.addcmul(b, y0, ab))
    x = torch.stack([x0, 1.0 - x0], dim=-1).reshape(*batch, 2)
    y = torch.stack([y0, 1.0 - y0], dim=-1).reshape(*batch, 2)
    return value.reshape(batch), x, y


def _bilinear(Q: torch.Tensor, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    return (x.unsqueeze(-1) * Q * y.unsqueeze(-2)).sum((-1, -2))


def _lp_row_player(Q: np.ndarray) -> tuple[float, np.ndarray]:
    """min_x max_j (x'Q)_j as an LP over (x, v)."""
    m, n = Q.shape
    c = np.zeros(m + 1)
    c[-1] = 1.0
    A_ub = np.hstack([Q.T, -np.ones((n, 1))])  # sum_i x_i Q_ij - v <= 0
    A_eq = np.concatenate([np.ones(m), [0.0]])[None]
    bounds = [(0, None)] * m + [(None, None)]
    res = linprog(c, A_ub=A_ub, b_ub=np.zeros(n), A_eq=A_eq, b_eq=[1.0], bounds=bounds, method="highs")
    if not res.success:  # pragma: no cover - a bounded LP over a simplex always solves
        raise RuntimeError(f"matrix-game LP failed: {res.message}")
    x = np.clip(res.x[:m], 0.0, None)
    return float(res.x[-1]), x / x.sum()


def solve_lp(Q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Solve every ``m x n`` game of a batch by linear programming (HiGHS).

    Each game is scaled by its largest entry first so that the LP's tolerances are relative.
    """
    shape = Q.shape
    m, n = shape[-2], shape[-1]
    flat = Q.detach().reshape(-1, m, n).cpu().double().numpy()
    values = np.empty(flat.shape[0])
    xs = np.empty((flat.shape[0], m))
    ys = np.empty((flat.shape[0], n))
    for k, G in enumerate(flat):
        scale = float(np.max(np.abs(G))) or 1.0
        Gs = G / scale
        v, x = _lp_row_player(Gs)
        _, y = _lp_row_player(-Gs.T)  # the column player minimises -Q'
        values[k] = v * scale
        xs[k], ys[k] = x, y
    to = dict(dtype=Q.dtype, device=Q.device)
    return (
        torch.as_tensor(values, **to).reshape(shape[:-2]),
        torch.as_tensor(xs, **to).reshape(*shape[:-2], m),
        torch.as_tensor(ys, **to).reshape(*shape[:-2], n),
    )


def solve(Q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Value and optimal mixed strategies of a batch of zero-sum games (rows minimise)."""
    if Q.dim() < 2:
        raise ValueError(f"a matrix game needs at least 2 dimensions, got shape {tuple(Q.shape)}")
    m, n = Q.shape[-2], Q.shape[-1]
    if (m, n) == (2, 2):
        return solve_2x2(Q)
    if m == 1:
        j = Q[..., 0, :].argmax(-1)
        y = torch.nn.functional.one_hot(j, n).to(Q.dtype)
        return Q[..., 0, :].amax(-1), torch.ones(*Q.shape[:-2], 1, dtype=Q.dtype, device=Q.device), y
    if n == 1:
        i = Q[..., :, 0].argmin(-1)
        x = torch.nn.functional.one_hot(i, m).to(Q.dtype)
        return Q[..., :, 0].amin(-1), x, torch.ones(*Q.shape[:-2], 1, dtype=Q.dtype, device=Q.device)
    return solve_lp(Q)


def solve_stage(Q: torch.Tensor, forced: tuple[int, int] | None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Values and equilibrium strategies of the stage games ``Q[s]`` of every state ``s``
    (``Q`` is ``[N, m, n]``); with ``forced = (i, j)`` the last state plays the pair forced by
    eq. prob_Q and is worth ``Q[N-1, i, j]``. Returns new tensors ``(V [N], x [N, m], y [N, n])``."""
    V, x, y = solve(Q)
    if forced is not None:
        i, j = forced
        V, x, y = V.clone(), x.clone(), y.clone()
        V[-1] = Q[-1, i, j]
        x[-1] = 0.0
        x[-1, i] = 1.0
        y[-1] = 0.0
        y[-1, j] = 1.0
    return V, x, y


def exploitability(Q: torch.Tensor, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """``max_j (x'Q)_j - min_i (Qy)_i`` per game: zero exactly at an equilibrium."""
    best_col = (x.unsqueeze(-1) * Q).sum(-2).amax(-1)
    best_row = (Q * y.unsqueeze(-2)).sum(-1).amin(-1)
    return best_col - best_row
