import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from dosrl.matrix_game import exploitability, solve, solve_2x2, solve_lp

floats = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)
# Few distinct values force ties, dominated rows/columns and other degenerate games.
small_ints = st.integers(-2, 2).map(float)


def _check_equilibrium(Q, v, x, y, tol):
    assert torch.all(x >= -1e-12) and torch.all(y >= -1e-12)
    torch.testing.assert_close(x.sum(-1), torch.ones_like(v), atol=1e-12, rtol=0)
    torch.testing.assert_close(y.sum(-1), torch.ones_like(v), atol=1e-12, rtol=0)
    scale = Q.abs().amax((-1, -2)) + 1.0
    assert torch.all(exploitability(Q, x, y) <= tol * scale)
    xQy = (x.unsqueeze(-1) * Q * y.unsqueeze(-2)).sum((-1, -2))
    assert torch.all((xQy - v).abs() <= tol * scale)


@settings(max_examples=150, deadline=None)
@given(st.lists(st.one_of(floats, small_ints), min_size=4, max_size=4))
def test_2x2_against_lp(entries):
    Q = torch.tensor(entries, dtype=torch.float64).reshape(1, 2, 2)
    v, x, y = solve_2x2(Q)
    _check_equilibrium(Q, v, x, y, 1e-12)
    v_lp, _, _ = solve_lp(Q)
    assert abs(float(v - v_lp)) <= 1e-7 * (float(Q.abs().max()) + 1.0)


def test_2x2_batch_random_and_degenerate():
    g = torch.Generator().manual_seed(0)
    Q = torch.randn(20000, 2, 2, generator=g, dtype=torch.float64) * 10.0 ** torch.randint(-3, 4, (20000, 1, 1), generator=g)
    Q[:2000] = torch.randint(-1, 2, (2000, 2, 2), generator=g).double()  # ties everywhere
    v, x, y = solve_2x2(Q)
    _check_equilibrium(Q, v, x, y, 1e-12)
    v_lp, _, _ = solve_lp(Q[::97])
    torch.testing.assert_close(v[::97], v_lp, atol=1e-6, rtol=1e-7)


def test_2x2_known_games():
    # matching pennies with costs: value 0, uniform play
    v, x, y = solve_2x2(torch.tensor([[[1.0, -1.0], [-1.0, 1.0]]], dtype=torch.float64))
    assert float(v) == 0.0
    torch.testing.assert_close(x, torch.tensor([[0.5, 0.5]], dtype=torch.float64))
    # pure saddle at (row 1, column 0)
    v, x, y = solve_2x2(torch.tensor([[[5.0, 6.0], [3.0, 4.0]]], dtype=torch.float64))
    assert float(v) == 4.0 and x[0, 1] == 1.0 and y[0, 1] == 1.0
    # huge entries: no overflow in the value
    Q = torch.tensor([[[1e300, -1e300], [-1e300, 1e300]]], dtype=torch.float64)
    v, x, y = solve_2x2(Q)
    assert torch.isfinite(v).all() and float(v) == 0.0


@settings(max_examples=40, deadline=None)
@given(st.integers(2, 4), st.integers(2, 4), st.integers(0, 10_000))
def test_general_games_against_nashpy(m, n, seed):
    import nashpy  # in the test extra: a missing install must fail here, not skip
    rng = np.random.default_rng(seed)
    A = rng.integers(-5, 6, size=(m, n)).astype(float) if seed % 3 == 0 else rng.normal(size=(m, n))
    Q = torch.tensor(A)[None]
    v, x, y = solve(Q)
    _check_equilibrium(Q, v, x, y, 1e-7)
    if seed % 3 == 0:
        return  # degenerate integer game: the exploitability certificate above is the check
    # nashpy: its row player maximises its payoff, so pass -A for our minimising rows.
    sx, sy = next(iter(nashpy.Game(-A, A).vertex_enumeration()))
    assert float(v[0]) == pytest.approx(float(sx @ A @ sy), abs=1e-6)


def test_solve_dispatch_shapes():
    Q = torch.randn(3, 5, 2, 2, dtype=torch.float64)
    v, x, y = solve(Q)
    assert v.shape == (3, 5) and x.shape == (3, 5, 2) and y.shape == (3, 5, 2)
    v, x, y = solve(torch.tensor([[[1.0, 3.0, 2.0]]], dtype=torch.float64))
    assert float(v) == 3.0 and y[0].argmax() == 1
    v, x, y = solve(torch.tensor([[[1.0], [-3.0]]], dtype=torch.float64))
    assert float(v) == -3.0 and x[0].argmax() == 1
