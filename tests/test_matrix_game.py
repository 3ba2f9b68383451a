import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from dosrl.matrix_game import exploitability, solve, solve_2x2, solve_lp, solve_simplex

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
    scale = 10.0 ** torch.randint(-3, 4, (20000, 1, 1), generator=g)
    Q = torch.randn(20000, 2, 2, generator=g, dtype=torch.float64) * scale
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


SHAPES = [(3, 3), (4, 4), (2, 5), (5, 2), (3, 7), (8, 8), (16, 16)]


def _families(m, n, count, g):
    """Random games and the degenerate kinds: ties everywhere, duplicate rows and columns, pure
    saddles, constant games, and entries spanning 1e-3 to 1e8 (within a game and across games)."""
    rand = torch.randn(count, m, n, generator=g, dtype=torch.float64)
    ties = torch.randint(-2, 3, (count, m, n), generator=g).double()
    dup = torch.randn(count, m, n, generator=g, dtype=torch.float64)
    dup[:, -1], dup[:, :, -1] = dup[:, 0], dup[:, :, 0]
    # a pure saddle at (i, j) of value -2: the largest entry of row i, the smallest of column j
    saddle = torch.randn(count, m, n, generator=g, dtype=torch.float64).clamp(-1.0, 1.0)
    i, j = torch.randint(0, m, (count,), generator=g), torch.randint(0, n, (count,), generator=g)
    rows = torch.arange(count)
    saddle[rows, i, :] = -3.0 + 0.9 * torch.rand(count, n, generator=g, dtype=torch.float64)
    saddle[rows, i, j] = -2.0
    const = torch.full((max(count // 10, 1), m, n), 3.5, dtype=torch.float64)
    wide = 10.0 ** (torch.rand(count, m, n, generator=g, dtype=torch.float64) * 11.0 - 3.0)
    scaled = torch.rand(count, m, n, generator=g, dtype=torch.float64) * 10.0 ** torch.randint(-3, 9, (count, 1, 1),
                                                                                               generator=g)
    return {"random": rand, "ties": ties, "duplicates": dup, "saddle": saddle, "constant": const, "wide": wide,
            "scaled": scaled}


@pytest.mark.parametrize("m, n", SHAPES)
def test_batched_simplex_is_exact_on_random_and_degenerate_games(m, n):
    g = torch.Generator().manual_seed(m * 100 + n)
    count = 600 if m * n <= 25 else 150
    for kind, Q in _families(m, n, count, g).items():
        v, x, y = solve(Q)
        spread = (Q.amax((1, 2)) - Q.amin((1, 2))).clamp(min=1e-300)
        assert torch.all(x >= 0) and torch.all(y >= 0), kind
        torch.testing.assert_close(x.sum(-1), torch.ones_like(v), atol=1e-12, rtol=0)
        torch.testing.assert_close(y.sum(-1), torch.ones_like(v), atol=1e-12, rtol=0)
        # an equilibrium, certified by its own exploitability (independent of any solver)
        assert torch.all(exploitability(Q, x, y) <= 1e-10 * spread), kind
        xQy = (x.unsqueeze(-1) * Q * y.unsqueeze(-2)).sum((-1, -2))
        assert torch.all((xQy - v).abs() <= 1e-10 * spread), kind
        # and the value of an independent LP solver (HiGHS at tolerance 1e-10) on a sample
        sample = torch.arange(0, Q.shape[0], max(Q.shape[0] // 25, 1))
        v_lp, _, _ = solve_lp(Q[sample])
        assert torch.all((v[sample] - v_lp).abs() <= 1e-8 * Q[sample].abs().amax((1, 2))), kind
    if m == 2 or n == 2:
        return
    sad = _families(m, n, 50, g)["saddle"]
    v, x, y = solve(sad)
    assert torch.allclose(v, torch.full_like(v, -2.0), atol=1e-13, rtol=0)  # the constructed saddle's value


def test_batched_simplex_many_equilibria_and_known_games():
    # rock-paper-scissors as costs: value 0, uniform play, the unique equilibrium
    rps = torch.tensor([[[0.0, 1.0, -1.0], [-1.0, 0.0, 1.0], [1.0, -1.0, 0.0]]], dtype=torch.float64)
    v, x, y = solve(rps)
    assert abs(float(v)) < 1e-14
    torch.testing.assert_close(x, torch.full((1, 3), 1 / 3, dtype=torch.float64))
    torch.testing.assert_close(y, torch.full((1, 3), 1 / 3, dtype=torch.float64))
    # optimal strategies forming a continuum (rows 0 and 1 are the same; columns 0 and 1 too):
    # the column player's best is column 2 whatever the rows do, the rows' best is 0 or 1 (value 2)
    Q = torch.tensor([[[1.0, 1.0, 2.0], [1.0, 1.0, 2.0], [0.0, 0.0, 3.0]]], dtype=torch.float64)
    v, x, y = solve(Q)
    assert float(v) == pytest.approx(2.0, abs=1e-14) and float(exploitability(Q, x, y)) <= 1e-14
    assert float(x[0, 2]) == 0.0 and float(y[0, 2]) == pytest.approx(1.0, abs=1e-14)


def test_batched_simplex_dtypes_and_batch_shapes():
    Q = torch.randn(4, 6, 3, 4, dtype=torch.float64)
    v, x, y = solve(Q)
    assert v.shape == (4, 6) and x.shape == (4, 6, 3) and y.shape == (4, 6, 4)
    v32, x32, y32 = solve(Q.float())
    assert v32.dtype == torch.float32 and x32.dtype == torch.float32
    torch.testing.assert_close(v32, v.float())
    for method in ("simplex", "lp"):
        vm, _, _ = solve(Q, method=method)
        torch.testing.assert_close(vm, v, atol=1e-8, rtol=1e-8)
    with pytest.raises(ValueError, match="method"):
        solve(Q, method="magic")
    # the 2x2 closed form and the simplex agree
    Q2 = torch.randn(500, 2, 2, dtype=torch.float64)
    torch.testing.assert_close(solve_simplex(Q2)[0], solve_2x2(Q2)[0], atol=1e-12, rtol=1e-12)
