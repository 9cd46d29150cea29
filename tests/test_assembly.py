"""The step matrix summed per nonzero block (the experimental GatherAssembly, no atomics) is the
matrix the force kernel's atomics sum (the default assembly): a second formulation of the same sums."""
import numpy as np
import pytest

import warpsoft as ws
from warpsoft.sim.batch import batch
from warpsoft.errors import ModelError
from warpsoft.solvers import WarpCG
from warpsoft.solvers.experimental import GatherAssembly
from warpsoft.solvers.implicit_euler import ImplicitEuler

from _systems import batch_robots as robots

ASSEMBLIES = {"atomic": None, "gather": GatherAssembly()}


def bent_batch(device, dtype="float64"):
    """A batch of two meshes and three materials, fixed nodes, bent by 10 steps of cable pulls."""
    joined, layout = batch(robots())
    sim = ws.Simulator(joined, dt=0.01, device=device, dtype=dtype, linear_solver=WarpCG(tol=1e-10))
    sim.run(0.1, tensions=layout.join([[0.2], [0.1], [0.3]]))
    return sim


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_gather_assembly_gives_the_atomic_matrix_and_rhs(device, dtype):
    sim = bent_batch(device, dtype)
    m, st = sim.model, sim.state
    out = {}
    for assembly in ("atomic", "gather"):
        s = ImplicitEuler(m, linear_solver="warp-cg", assembly=ASSEMBLIES[assembly])
        s.assemble(st.q, st.v, st.q, sim.control.tensions, sim.dt, first=True)
        out[assembly] = (s.A.values.numpy().astype(np.float64).copy(), s.rhs.numpy().astype(np.float64),
                         s.rot.numpy())
    A_at, b_at, R_at = out["atomic"]
    A_ga, b_ga, R_ga = out["gather"]
    assert np.abs(R_at - np.eye(3)).max() > 1e-3  # bent: the rotations matter
    fixed = m.fixed.numpy() != 0
    assert fixed.any()
    eps = np.finfo(m.np_dtype).eps
    scale = np.abs(A_at).max()
    np.testing.assert_allclose(A_ga, A_at, rtol=0, atol=64 * eps * scale)
    np.testing.assert_allclose(b_ga, b_at, rtol=0, atol=64 * eps * np.abs(b_at).max())
    # the fixed rows and columns: identity on the diagonal, zero elsewhere, in both
    rows, cols = m.block_row.numpy(), m.block_col.numpy()
    touched = fixed[rows] | fixed[cols]
    expect = np.where((rows == cols)[:, None, None], np.eye(3), 0.0)
    np.testing.assert_array_equal(A_ga[touched], expect[touched])


def test_gather_assembly_steps_like_the_atomic_one(device):
    joined, layout = batch(robots())
    u = layout.join([[0.2], [0.1], [0.3]])
    runs = {a: ws.Simulator(joined, dt=0.01, device=device, linear_solver=WarpCG(tol=1e-12),
                              assembly=ASSEMBLIES[a])
            .run(0.2, tensions=u).positions for a in ("atomic", "gather")}
    d = np.abs(runs["atomic"][-1] - runs["atomic"][0]).max()
    assert d > 1e-4
    assert np.abs(runs["gather"] - runs["atomic"]).max() <= 1e-9 * d


def test_unknown_assembly_is_refused():
    sim = ws.Simulator(robots()[0], dt=0.01)
    with pytest.raises(ModelError, match=r"assembly must be None \('atomic'\) or an assembly object.*; got 'scatter'"):
        ImplicitEuler(sim.model, assembly="scatter")
