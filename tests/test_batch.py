"""A batch of robots is one block-diagonal system whose robots do not couple:
robot k of a batch follows the trajectory it follows alone."""
import numpy as np
import pytest

import warpsoft as ws
from warpsoft.sim.batch import batch
from warpsoft.solvers import make

from _systems import batch_beam as beam, batch_robots as robots


@pytest.mark.parametrize("solver, tol", [("scipy-direct", None), ("scipy-lagged-lu", 1e-12), ("warp-cg", 1e-12)])
def test_batched_robots_match_their_runs_alone(device, solver, tol):
    if solver.startswith("scipy") and device != "cpu":
        pytest.skip("scipy solvers run on the cpu device")
    rs = robots()
    tensions = [[0.2], [0.1], [0.3]]
    alone = []
    for r, u in zip(rs, tensions):
        sim = ws.Simulator(r, dt=0.01, device=device, linear_solver=make(solver, tol=tol))
        alone.append(sim.run(0.3, tensions=u))
    joined, layout = batch(robots())
    assert layout.size == 3 and joined.num_cables == 3
    sim = ws.Simulator(joined, dt=0.01, device=device, linear_solver=make(solver, tol=tol))
    tr = sim.run(0.3, tensions=layout.join(tensions))
    parts = layout.split(tr, rs)
    for k, (a, b) in enumerate(zip(alone, parts)):
        d = a.positions - a.positions[0]
        err = np.abs(b.positions - a.positions).max() / np.abs(d).max()
        assert err < (1e-9 if solver == "scipy-direct" else 1e-7), (k, err)
        np.testing.assert_allclose(b.tensions, a.tensions)


def test_batch_rejects_mixed_step_parameters():
    """Gravity, polar_iterations and the mass kind are shared by a batch (per-robot Rayleigh
    coefficients are not: tests/test_batch_damping.py)."""
    a = beam(2e5, (4, 1, 1))
    mesh = ws.mesh.beam(size=(0.05, 0.01, 0.01), cells=(4, 1, 1))
    other = lambda **kw: ws.SoftRobot(mesh, ws.Material(2e5, 0.3, 1000.0), **kw)
    with pytest.raises(ws.ModelError, match="robot 1 has gravity"):
        batch([a, other(gravity=(0.0, 0.0, -9.81))])
    with pytest.raises(ws.ModelError, match="robot 1 has polar_iterations=2"):
        batch([a, other(polar_iterations=2)])
    with pytest.raises(ws.ModelError, match="robot 1 uses mass='consistent'"):
        batch([a, other(mass="consistent")])
    batch([a, other(rayleigh_mass=0.9)])  # another Rayleigh pair: accepted
    with pytest.raises(ws.ModelError, match="at least one"):
        batch([])


def test_batch_pattern_tiled_from_one_robot_equals_the_whole_mesh_pattern():
    """The block pattern of B copies of one mesh, tiled from the first robot's, is the pattern
    built from the joined mesh directly (offsets, columns, rows and every element's block
    positions); a batch of two meshes takes the whole-mesh path."""
    from warpsoft.sim.model import batch_block_pattern, block_pattern

    same = [beam(E, (8, 2, 2)) for E in (2e5, 3e5, 4e5)]
    for group in (same, robots()):  # robots(): two meshes, the whole-mesh path
        joined, layout = batch(group)
        tets, N = joined.mesh.tets, joined.mesh.num_nodes
        tiled = batch_block_pattern(tets, N, layout.node_offsets, layout.tet_offsets)
        whole = block_pattern(tets, N)
        assert len(tiled) == len(whole) == 4
        for a, b in zip(tiled, whole):
            np.testing.assert_array_equal(a, b)
