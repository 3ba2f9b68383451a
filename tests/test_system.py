import control
import numpy as np
import pytest
import scipy.linalg

from dosrl.errors import ConfigError
from dosrl.system import cost_table, finite_horizon_riccati, kalman_posterior_sequence, make_system

from .conftest import PAPER, SCALAR, THREE


def _random_stabilisable(seed=7, n=4, m=2, p=2):
    # a generic draw is stabilisable and detectable; A is scaled to rho(A) = 1.15, unstable
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    A *= 1.15 / np.max(np.abs(np.linalg.eigvals(A)))
    spd = [(G @ G.T + 0.1 * np.eye(len(G))) for G in (rng.normal(size=(k, k)) for k in (n, p, n, m))]
    return dict(A=A, B=rng.normal(size=(n, m)), C=rng.normal(size=(p, n)), Q=spd[0], R=spd[1], W=spd[2], U=spd[3])


CASES = {"paper": PAPER, "scalar": SCALAR, "three": THREE, "random": _random_stabilisable()}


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
    rng = np.random.default_rng(5)
    cases = list(CASES.values()) + [
        dict(A=rng.normal(size=(n, n)) * 0.9, B=rng.normal(size=(n, 1)), C=rng.normal(size=(1, n)),
             Q=np.eye(n), R=[[1.0]], W=np.eye(n), U=[[0.5]]) for n in (1, 2, 3) for _ in range(3)]
    checked = 0
    for case in cases:
        try:
            sys_ = make_system(**{k: case[k] for k in ("A", "B", "C", "Q", "R", "W", "U")})
        except ConfigError:  # an undetectable or unstabilisable draw of the rng(5) ones
            assert not any(case is named for named in CASES.values())
            continue
        checked += 1
        A, B, C, Q, R, W, U = (np.atleast_2d(np.asarray(case[k], dtype=float)) for k in "ABCQRWU")
        F, S, _ = control.dlqr(A, B, W, U)
        P, _, _ = control.dare(A.T, C.T, Q, R)
        np.testing.assert_allclose(sys_.S, S, rtol=1e-14, atol=0)
        np.testing.assert_allclose(sys_.F, F, rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose(sys_.P_prior, P, rtol=1e-13, atol=1e-15)
        K = P @ C.T @ np.linalg.inv(C @ P @ C.T + R)
        np.testing.assert_allclose(sys_.Pbar, P - K @ C @ P, rtol=1e-12, atol=1e-14)
    assert checked >= len(CASES) + 5


@pytest.mark.parametrize("dt", [1, True, 0.05])
@pytest.mark.parametrize("name", sorted(CASES))
def test_a_statespace_gives_the_system_the_arrays_give(name, dt):
    case = CASES[name]
    from_arrays = make_system(**case)
    plant = control.ss(case["A"], case["B"], case["C"], 0, dt=dt)
    from_ss = make_system(plant, Q=case["Q"], R=case["R"], W=case["W"], U=case["U"])
    for key in ("A", "B", "C", "S", "F", "P_prior", "Pbar", "kalman_gain", "M"):
        np.testing.assert_array_equal(getattr(from_ss, key), getattr(from_arrays, key), err_msg=key)
    # and back: the open-loop plant is ss(A, B, C, 0) in sampling steps
    back = from_arrays.to_statespace()
    assert back.dt == 1
    for key in "ABC":
        np.testing.assert_array_equal(getattr(back, key), np.atleast_2d(np.asarray(case[key], dtype=float)))
    np.testing.assert_array_equal(back.D, 0)
    np.testing.assert_array_equal(make_system(back, Q=case["Q"], R=case["R"], W=case["W"], U=case["U"]).S,
                                  from_arrays.S)


_PAPER_SS = dict(A=PAPER["A"], B=PAPER["B"], C=PAPER["C"])
_NOISE = {k: PAPER[k] for k in "QRWU"}


@pytest.mark.parametrize(
    "plant, kw, pattern",
    [
        (dict(dt=0), {}, r"system\.dt must be discrete.*got dt = 0 \(continuous time\)"),
        (dict(dt=None), {}, r"system\.dt must be discrete.*got dt = None \(an unspecified time base\)"),
        (dict(D=[[0.5]]), {}, r"system\.D must be zero: .*no feedthrough.*0\.5"),
        ({}, dict(B=PAPER["B"]), r"system\.B is given twice.*allowed with a StateSpace: B = None"),
        ({}, dict(C=PAPER["C"]), r"system\.C is given twice"),
        ({}, dict(Q=None), r"system\.Q is missing"),
        ({}, dict(R=None), r"system\.R is missing"),
        ({}, dict(W=None), r"system\.W is missing"),
        ({}, dict(U=None), r"system\.U is missing"),
    ],
)
def test_statespaces_that_are_not_the_model_are_refused(plant, kw, pattern):
    spec = {"D": 0, "dt": 1, **plant}
    sys_ = control.ss(_PAPER_SS["A"], _PAPER_SS["B"], _PAPER_SS["C"], spec["D"], dt=spec["dt"])
    with pytest.raises(ConfigError, match=pattern):
        make_system(sys_, **{**_NOISE, **kw})


def test_a_transfer_function_is_refused_with_a_way_out():
    with pytest.raises(ConfigError, match=r"system\.A must be a matrix or a discrete-time control\.StateSpace, "
                                          r"got a TransferFunction; convert it with control\.ss"):
        make_system(control.tf([1.0], [1.0, -1.1], dt=1), **{k: SCALAR[k] for k in "QRWU"})


def test_missing_matrices_of_a_plain_call_are_named():
    with pytest.raises(ConfigError, match=r"system\.C is missing"):
        make_system(A=PAPER["A"], B=PAPER["B"], **_NOISE)


@pytest.mark.parametrize("name", sorted(CASES))
def test_closed_loop_poles_are_the_regulator_s_and_the_estimator_s(name):
    sys_ = make_system(**CASES[name])
    A, B, C = (np.atleast_2d(np.asarray(CASES[name][k], dtype=float)) for k in "ABC")
    # separation: eig(A - B F) from python-control's LQR and, for the error dynamics, the
    # eigenvalues of its (prior-form) Kalman predictor, eig(A - L C) = eig(A (I - K C))
    _, _, E_reg = control.dlqr(A, B, sys_.W, sys_.U)
    _, _, E_est = control.dlqe(A, np.eye(len(A)), C, sys_.Q, sys_.R)
    poles = sys_.closed_loop().poles()
    # compared as characteristic polynomials: no pairing of (complex) roots to get wrong
    np.testing.assert_allclose(np.poly(poles), np.poly(np.concatenate([E_reg, E_est])), atol=1e-10)
    assert np.max(np.abs(poles)) < 1


@pytest.mark.parametrize("name", sorted(CASES))
def test_closed_loop_stationary_covariance_is_the_filter_s(name):
    s = make_system(**CASES[name])
    n, m = s.n_x, s.B.shape[1]
    loop = s.closed_loop()
    noise = scipy.linalg.block_diag(s.Q, s.R)
    drive = loop.B @ noise @ loop.B.T
    X = control.dlyap(loop.A, 0.5 * (drive + drive.T))  # dlyap wants it symmetric to the last bit
    cov_x, cov_xe, cov_e = X[:n, :n], X[:n, n:], X[n:, n:]
    # the error's covariance is the posterior Pbar; the estimate is orthogonal to the error, so
    # cov(x, e) = cov(e) and cov(x) = cov(xhat) + Pbar, where xhat+ = (A - B F) xhat + K (innovation)
    # and the innovation term's covariance is P_prior - Pbar
    np.testing.assert_allclose(cov_e, s.Pbar, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(cov_xe, s.Pbar, rtol=1e-8, atol=1e-10)
    Acl = s.A - s.B @ s.F
    cov_xhat = scipy.linalg.solve_discrete_lyapunov(Acl, s.P_prior - s.Pbar)
    np.testing.assert_allclose(cov_x, cov_xhat + s.Pbar, rtol=1e-8, atol=1e-10)
    # the average stage cost of the outputs [x; u] is tr(S Q) + tr(M Pbar): the separated game's
    # state cost at tau = 0 on top of the LQG constant (docs/model.md)
    cov_out = loop.C @ X @ loop.C.T
    cost = np.trace(scipy.linalg.block_diag(s.W, s.U) @ cov_out)
    assert cost == pytest.approx(s.lqg_constant + np.trace(s.M @ s.Pbar), rel=1e-9)
    assert loop.noutputs == n + m and loop.ninputs == n + s.C.shape[0]
