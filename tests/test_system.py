import numpy as np
import pytest

from dosrl.errors import ConfigError
from dosrl.system import cost_table, finite_horizon_riccati, kalman_posterior_sequence, make_system

from .conftest import PAPER


def test_paper_feedback_gain(paper_system):
    # Section 5: L = [-0.39, -0.63]
    np.testing.assert_allclose(paper_system.feedback_gain, [[-0.39, -0.63]], atol=5e-3)


def test_riccati_solutions(paper_system):
    s = paper_system
    A, B, W, U, S = s.A, s.B, s.W, s.U, s.S
    rhs = A.T @ S @ A + W - A.T @ S @ B @ np.linalg.solve(B.T @ S @ B + U, B.T @ S @ A)
    np.testing.assert_allclose(S, rhs, atol=1e-9)
    # M = A'SA + W - S equals F'(B'SB + U)F
    np.testing.assert_allclose(s.M, s.F.T @ (B.T @ S @ B + U) @ s.F, atol=1e-9)


def test_pbar_is_the_posterior_fixed_point(paper_system):
    # Iterate the Kalman filter (eq. xks) from a large P0: it converges to Pbar, and f(Pbar) is the prior.
    seq = kalman_posterior_sequence(paper_system, 100 * np.eye(2), 400)
    np.testing.assert_allclose(seq[-1], paper_system.Pbar, atol=1e-10)
    np.testing.assert_allclose(paper_system.f(paper_system.Pbar), paper_system.P_prior, atol=1e-10)
    assert np.trace(paper_system.Pbar) < np.trace(paper_system.P_prior)


def test_cost_table(paper_system):
    s = paper_system
    c = cost_table(s, 5)
    X = s.Pbar
    for tau in range(6):
        assert c[tau] == pytest.approx(np.trace(s.M @ X), rel=1e-12)
        X = s.A @ X @ s.A.T + s.Q
    # grows like rho(A)^(2 tau) = 1.44^tau
    c = cost_table(s, 200)
    assert c[200] / c[199] == pytest.approx(1.44, rel=1e-3)


def test_finite_riccati_converges_backwards(paper_system):
    S, F, M = finite_horizon_riccati(paper_system, 200)
    np.testing.assert_allclose(S[0], paper_system.S, atol=1e-8)
    np.testing.assert_allclose(M[0], paper_system.M, atol=1e-8)
    np.testing.assert_allclose(S[-1], paper_system.W)


def _with(**kw):
    d = dict(PAPER)
    d.update(kw)
    return d


@pytest.mark.parametrize(
    "kw, field",
    [
        (dict(A=[[1.0, 2.0, 3.0]]), "system.A"),
        (dict(B=[[1.0]]), "system.B"),
        (dict(C=[[1.0, 1.0, 1.0]]), "system.C"),
        (dict(Q=[[1.0, 0.0], [0.0, -1.0]]), "system.Q"),
        (dict(Q=[[1.0, 0.5], [0.0, 1.0]]), "system.Q"),
        (dict(R=[[0.0]]), "system.R"),
        (dict(W=[[1.0]]), "system.W"),
        (dict(U=[[-2.0]]), "system.U"),
        (dict(A=[[1.2, 0.0], [0.0, 1.0]], B=[[1.0], [0.0]]), "not stabilisable"),
        (dict(A=[[1.2, 0.0], [0.0, 1.1]], C=[[1.0, 0.0]]), "not detectable"),
        (dict(A=[["a", 1.0], [0.0, 1.0]]), "system.A"),
    ],
)
def test_bad_systems_are_refused(kw, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        make_system(**_with(**kw))


def test_stable_uncontrollable_mode_is_fine():
    # An uncontrollable but stable mode is stabilisable.
    make_system(**_with(A=[[1.2, 0.0], [0.0, 0.5]], B=[[1.0], [0.0]]))


def test_overflow_names_tau(paper_system):
    with pytest.raises(ConfigError, match=r"tau = 19\d\d"):
        cost_table(paper_system, 2500)
