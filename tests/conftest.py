"""Shared fixtures: devices to test on, the shared reference data folder."""
import os
from pathlib import Path

import numpy as np
import pytest
import warp as wp

import warpsoft  # noqa: E402,F401  (sets Warp's log level)

wp.init()

# CI clones the repository next to shared/, as /work/main and /work/shared (or WARPSOFT_SHARED)
SHARED = Path(os.environ.get("WARPSOFT_SHARED", Path(__file__).resolve().parents[2] / "shared"))
TRUNK_DIR = SHARED / "meshes" / "softrobots-trunk"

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


def require_shared():
    if not (TRUNK_DIR / "trunk.vtk").exists():
        pytest.skip(f"reference data not found at {TRUNK_DIR} (a user's checkout without ../shared); CI provides it")
    return TRUNK_DIR


def shared_trunk_robot(**kw):
    """The SoftRobots trunk scene of ../shared (units converted to SI)."""
    import json

    import warpsoft as ws

    d = require_shared()
    mesh = ws.TetMesh.load(d / "trunk.vtk", scale=1e-3)
    opts = dict(rayleigh_mass=0.1, rayleigh_stiffness=0.1, gravity=(0.0, -9.81, 0.0), mass="uniform", total_mass=0.042)
    opts.update(kw)
    robot = ws.SoftRobot(mesh, ws.Material(young=450e3, poisson=0.45, density=1080.0), **opts)
    robot.fix_box((-0.02, -0.02, 0.0), (0.02, 0.02, 0.02))
    cables = json.loads((d / "trunk_cables.json").read_text())
    for name, c in cables.items():
        pts = np.asarray(c["all_points"])[c["indices_used"]] * 1e-3
        robot.add_cable(pts, name=name.replace("cable", ""))
    return robot


def exact(device):
    """Solver options for tests that need the implicit step solved to round-off: the CPU
    default is a (lagged-)LU solve; CUDA's CG needs a tight tolerance instead."""
    return {} if device == "cpu" else dict(tol=1e-12)
