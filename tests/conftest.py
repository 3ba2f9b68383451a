import os
import warnings

import numpy as np
import pytest

from dosrl.cli.runtime import apply_threads, resolve_threads
from dosrl.game import make_game
from dosrl.system import make_system

# The threads of the commands' threads=auto, in or out of pytest-xdist: one torch and one BLAS
# thread per process (the commands the tests start run with threads=auto, their default), not one
# per core each fighting for the other's core (docs/configuration.md, "Threads")
apply_threads(resolve_threads("auto"))
for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

PAPER = dict(
    A=[[1.2, 1.0], [0.0, 1.0]], B=[[1.0], [2.0]], C=[[1.0, 1.0]],
    Q=np.eye(2), R=[[1.0]], W=np.eye(2), U=[[1.0]],
)
SCALAR = dict(A=[[1.1]], B=[[1.0]], C=[[1.0]], Q=[[1.0]], R=[[0.5]], W=[[1.0]], U=[[0.1]])
THREE = dict(
    A=[[1.05, 0.2, 0.0], [0.0, 0.9, 0.3], [0.1, 0.0, 0.8]],
    B=[[1.0, 0.0], [0.0, 1.0], [0.5, 0.5]],
    C=[[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]],
    Q=0.5 * np.eye(3), R=0.2 * np.eye(2), W=np.diag([2.0, 1.0, 1.0]), U=np.eye(2),
)


@pytest.fixture(scope="session")
def paper_system():
    return make_system(**PAPER)


@pytest.fixture(scope="session")
def scalar_system():
    return make_system(**SCALAR)


@pytest.fixture(scope="session")
def three_system():
    return make_system(**THREE)


def quiet_game(system, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return make_game(system, **kw)
