"""Shared fixtures: devices to test on, BLAS threads, a random generator. The shared test
systems and helpers (reference data folder, robots, synthetic systems) are in _systems.py."""
import numpy as np
import pytest
import warp as wp

from warpsoft.cli import quiet_warp

quiet_warp()
wp.init()

DEVICES = ["cpu"] + (["cuda:0"] if wp.is_cuda_available() else [])


@pytest.fixture(params=DEVICES)
def device(request):
    return request.param


@pytest.fixture(scope="module")
def one_blas_thread():
    """One BLAS thread for modules of tiny dense matrices: fastest, and it avoids OpenBLAS
    busy-waiting (10x slow-downs) when the 2 shared cores are busy."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        yield
        return
    with threadpool_limits(limits=1, user_api="blas"):
        yield


@pytest.fixture
def rng():
    return np.random.default_rng(1234)

