import os

# One BLAS thread, for the tests and the processes they start (set before numpy loads OpenBLAS): the
# matrices here are small, and on two busy cores OpenBLAS's threads wait for each other. A least
# squares fit of identification's size takes 0.6 s so against 0.07 s on one thread under load.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402


def pytest_xdist_auto_num_workers(config: pytest.Config) -> int:
    """Workers for `-n auto` (pyproject's addopts): one per core this process may use, and one more.
    A test that starts services mostly waits for them: in one process the suite kept two cores only
    half busy."""
    return len(os.sched_getaffinity(0)) + 1


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
