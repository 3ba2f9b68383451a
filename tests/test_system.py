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


def test_the_riccati_solutions_are_python_control_s():
    # dosrl.system calls SciPy's solve_discrete_are directly (importing python-control costs 2 s
    # of every command's start); python-control's dlqr and dare, without slycot, do the same
    control = pytest.importorskip("control")
    rng = np.random.default_rng(5)
    cases = [PAPER] + [dict(A=rng.normal(size=(n, n)) * 0.9, B=rng.normal(size=(n, 1)), C=rng.normal(size=(1, n)),
                            Q=np.eye(n), R=[[1.0]], W=np.eye(n), U=[[0.5]]) for n in (1, 2, 3) for _ in range(3)]
    for case in cases:
        try:
            sys_ = make_system(**{k: case[k] for k in ("A", "B", "C", "Q", "R", "W", "U")})
        except ConfigError:  # an undetectable or unstabilisable draw
            continue
        A, B, C, Q, R, W, U = (np.atleast_2d(np.asarray(case[k], dtype=float)) for k in "ABCQRWU")
        F, S, _ = control.dlqr(A, B, W, U)
        P, _, _ = control.dare(A.T, C.T, Q, R)
        np.testing.assert_allclose(sys_.S, S, rtol=1e-14, atol=0)
        np.testing.assert_allclose(sys_.F, F, rtol=1e-13, atol=1e-15)
        K = P @ C.T @ np.linalg.inv(C @ P @ C.T + R)
        np.testing.assert_allclose(sys_.Pbar, P - K @ C @ P, rtol=1e-12, atol=1e-14)
