import numpy as np
import pytest

import hierlin as hl


@pytest.fixture(scope="session")
def model():
    return hl.QuadLoad()


@pytest.fixture(scope="session")
def ctrl7(model):
    return hl.HierarchicalController(model, hl.Saddle(period=7.0))


@pytest.fixture(scope="session")
def paper_run(model, ctrl7):
    """The paper's run: T = 7, three periods, from eq. (18)."""
    return hl.simulate(model, ctrl7, hl.paper_initial_state(), t_end=21.0)


def random_states(rng, n, spread=0.3):
    """Valid states near hover: unit q and p, omega orthogonal to p."""
    q = np.tile([1.0, 0, 0, 0], (n, 1)) + spread * rng.normal(size=(n, 4)) * [0.3, 1, 1, 1]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    p = np.tile([0, 0, -1.0], (n, 1)) + spread * rng.normal(size=(n, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    w = spread * rng.normal(size=(n, 3))
    w -= np.sum(w * p, axis=1, keepdims=True) * p
    x = np.concatenate([q, spread * rng.normal(size=(n, 3)), rng.normal(size=(n, 3)),
                        rng.normal(size=(n, 3)), p, w], axis=1)
    return x


def pytest_configure(config):
    """Compiled kernels of the test session go to a fresh cache (never the user's)."""
    import os
    import tempfile

    if "HIERLIN_CACHE_DIR" not in os.environ:
        os.environ["HIERLIN_CACHE_DIR"] = tempfile.mkdtemp(prefix="hierlin-test-cache-")
