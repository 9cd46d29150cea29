"""The fused CG (warpsoft.solvers.fused_cg, Chronopoulos-Gear recurrences in three launches per iteration).

Independent truths: a textbook preconditioned CG (Hestenes-Stiefel recurrences, two reductions per
iteration) in numpy on the same matrix and the same preconditioner, written out densely (in exact
arithmetic both give the same iterates); a sparse LU solve; each robot of a batch run alone.
"""
import numpy as np
import pytest
import warp as wp

import warpsoft as ws
from warpsoft.sim.batch import batch
from warpsoft.solvers import FusedCG as FusedCGOptions
from warpsoft.solvers import RotatedRestInverse, make
from warpsoft.solvers.experimental import FusedCGUpper, RotatedTwoLevel
from warpsoft.solvers.fused_cg import FusedCGLoop as FusedCG
from warpsoft.solvers.preconditioners import as_preconditioner, rest_matrix


def fused(matvec="rows", **options):
    """The FusedCG options with `matvec` (the experimental FusedCGUpper for "upper")."""
    return FusedCGUpper(**options) if matvec == "upper" else FusedCGOptions(matvec=matvec, **options)

from _systems import beam


def textbook_pcg(A, b, M, x0, tol, max_iterations=10000):
    """Hestenes-Stiefel PCG with the dense preconditioner M; (x, iterations) to ||r|| <= tol ||b||."""
    x = x0.copy()
    r = b - A @ x
    z = M @ r
    p = z.copy()
    rz = r @ z
    for k in range(max_iterations):
        if np.linalg.norm(r) <= tol * np.linalg.norm(b):
            return x, k
        Ap = A @ p
        alpha = rz / (p @ Ap)
        x += alpha * p
        r -= alpha * Ap
        z = M @ r
        rz, rz_old = r @ z, rz
        p = z + (rz / rz_old) * p
    raise AssertionError("textbook PCG did not converge")


def bent_solver(device, preconditioner, product="gemv", matvec="rows"):
    """A fused-cg solver with its matrix and right-hand side assembled on the beam bent by its
    cable (element rotations far from the rest shape's)."""
    robot = beam()
    eq = robot.equilibrium([0.3])
    pre = {"rotated-rest-inverse": lambda: RotatedRestInverse(product=product, storage="float64"),
           "rotated-two-level": RotatedTwoLevel}.get(preconditioner, lambda: as_preconditioner(preconditioner))()
    sim = ws.Simulator(robot, dt=0.01, device=device, linear_solver=fused(matvec, tol=1e-10, preconditioner=pre))
    s, m = sim.solver, sim.model
    s.prepare(sim.dt)
    q = wp.array(eq.positions.astype(m.np_dtype), dtype=m.vec3, device=m.device)
    v = wp.array(np.tile([0.0, -0.02, 0.01], (robot.num_nodes, 1)).astype(m.np_dtype), dtype=m.vec3, device=m.device)
    sim.control.tensions.assign(np.array([0.1], dtype=m.np_dtype))
    s.assemble(q, v, q, sim.control.tensions, sim.dt, first=True)
    return s, m


def block_diagonal(blocks):
    N = len(blocks)
    M = np.zeros((3 * N, 3 * N))
    for i, blk in enumerate(blocks):
        M[3 * i:3 * i + 3, 3 * i:3 * i + 3] = blk
    return M


def dense_preconditioner(solver):
    """The preconditioner as a dense matrix, from its parts (written out here, not by its code)."""
    P = solver.preconditioner
    if P.name == "block-jacobi":
        return block_diagonal(P.inv.numpy())
    R = block_diagonal(P.R.numpy())
    if P.name == "rotated-two-level":
        V = P.V.numpy().astype(np.float64)
        return block_diagonal(P.jacobi.inv.numpy()) + R @ V @ np.diag(1.0 / P.eigenvalues) @ V.T @ R.T
    return R @ P.dense().astype(np.float64) @ R.T


@pytest.mark.parametrize("preconditioner,product,matvec", [
    ("block-jacobi", "gemv", "rows"), ("block-jacobi", "gemv", "blocks"), ("rotated-rest-inverse", "gemv", "rows"),
    ("rotated-rest-inverse", "packed", "rows"), ("rotated-rest-inverse", "packed", "blocks"),
    ("rotated-rest-inverse", "gemm", "rows"), ("rotated-two-level", "-", "rows"), ("rotated-two-level", "-", "blocks"),
    ("block-jacobi", "gemv", "upper"), ("rotated-rest-inverse", "gemm", "upper"), ("rotated-two-level", "-", "upper")])
def test_fused_cg_follows_textbook_pcg(device, preconditioner, product, matvec):
    s, m = bent_solver(device, preconditioner, product, matvec)
    A = s.step_matrix().tocsr()
    b = s.rhs.numpy().ravel().astype(np.float64)
    x0 = np.random.default_rng(3).normal(scale=1e-4, size=b.size)
    x0[np.repeat(m.fixed.numpy() != 0, 3)] = 0.0
    ref, k_ref = textbook_pcg(A, b, dense_preconditioner(s), x0, s.tol)
    x = wp.array(x0.reshape(-1, 3), dtype=m.vec3, device=m.device)
    its, unconverged, rel = FusedCG(s, s.tol, 1000, matvec=matvec).solve(s.rhs, x)
    assert unconverged == 0 and rel <= s.tol
    assert abs(its - k_ref) <= 1, (its, k_ref)
    got = x.numpy().ravel()
    assert np.linalg.norm(A @ got - b) <= s.tol * np.linalg.norm(b) * (1 + 1e-6)
    assert np.linalg.norm(got - ref) <= 1e-8 * np.linalg.norm(ref)
    assert k_ref > (2 if preconditioner == "rotated-rest-inverse" else 20)  # the solve is not trivial


def test_two_level_coarse_space_is_the_softest_modes_of_the_rest_matrix():
    """V, Lambda of the two-level preconditioner: eigenpairs of A_0 (residual), and the k smallest
    eigenvalues of A_0 (a dense eigensolver as the independent truth)."""
    sim = ws.Simulator(beam(), dt=0.01, linear_solver=FusedCGOptions(preconditioner=RotatedTwoLevel(coarse_modes=12)))
    sim.solver.prepare(sim.dt)
    P = sim.solver.preconditioner
    assert isinstance(P, RotatedTwoLevel) and P.V.shape == (3 * beam().num_nodes, 12)
    A0 = rest_matrix(sim.solver, sim.dt, beam().num_nodes).toarray()
    V = P.V.numpy()
    assert np.linalg.norm(A0 @ V - V * P.eigenvalues) <= 1e-8 * np.linalg.norm(A0)
    np.testing.assert_allclose(np.sort(P.eigenvalues), np.linalg.eigvalsh(A0)[:12], rtol=1e-8)
    with pytest.raises(ws.ModelError, match="coarse_modes"):
        RotatedTwoLevel(coarse_modes=0).build(sim.solver, sim.dt)


def test_fused_cg_stops_each_robot_on_its_own_test_and_caps_iterations(device):
    """A robot with a zero right-hand side converges at once and stays at zero while the others
    iterate; with max_iterations the solve stops there and counts the robots left."""
    youngs = [2e5, 3e5, 6e5]
    joined, layout = batch([beam(E) for E in youngs])
    sim = ws.Simulator(joined, dt=0.01, device=device, linear_solver=FusedCGOptions(tol=1e-10))
    s, m = sim.solver, sim.model
    s.prepare(sim.dt)
    s.assemble(sim.state.q, sim.state.v, sim.state.q, sim.control.tensions, sim.dt, first=True)
    b = s.rhs.numpy()
    b[layout.nodes(1)] = 0.0
    rhs = wp.array(b, dtype=m.vec3, device=m.device)
    x = wp.zeros_like(rhs)
    its, unconverged, _ = FusedCG(s, s.tol, 1000).solve(rhs, x)
    assert unconverged == 0 and its > 3
    got = x.numpy()
    assert np.all(got[layout.nodes(1)] == 0.0)
    A = s.step_matrix().tocsr()
    for k in (0, 2):
        nodes = layout.nodes(k)
        idx = np.arange(3 * nodes.start, 3 * nodes.stop)
        r = (A @ got.ravel() - b.ravel())[idx]
        assert np.linalg.norm(r) <= s.tol * np.linalg.norm(b.ravel()[idx]) * (1 + 1e-6)
    # at the rest shape the inverse (built from robot 0's material) is exact for robot 0: it stops
    # after one iteration, robot 1 at once, robot 2 (another Young's modulus) is cut at 3
    x.zero_()
    cg = FusedCG(s, s.tol, 3)
    its, unconverged, rel = cg.solve(rhs, x)
    assert its == 3 and unconverged == 1 and rel > s.tol
    assert cg.F.numpy()[:3].tolist() == [1, 1, 0]


@pytest.mark.parametrize("matvec", ["rows", "blocks", "upper"])
def test_mixed_batch_with_fused_cg_matches_runs_alone(device, matvec):
    """Robots of different meshes (block Jacobi, per-robot scalars) each follow their run alone."""
    robots = [beam(cells=(8, 2, 2)), beam(4e5, cells=(6, 1, 2), length=0.04)]
    tensions = [[0.1], [0.05]]
    alone = [ws.Simulator(r, dt=0.01, linear_solver="scipy-direct").run(0.1, tensions=u)
             for r, u in zip(robots, tensions)]
    joined, layout = batch(robots)
    sim = ws.Simulator(joined, dt=0.01, device=device, linear_solver=fused(matvec, tol=1e-12))
    tr = sim.run(0.1, tensions=layout.join(tensions))
    assert sim.solver.preconditioner.name == "block-jacobi"
    for a, part in zip(alone, layout.split(tr, robots)):
        d = np.abs(a.positions[-1] - a.positions[0]).max()
        assert np.abs(part.positions[-1] - a.positions[-1]).max() <= 1e-8 * d


@pytest.mark.parametrize("gemm_min_robots", [1, 16])
def test_two_level_coarse_product_matches_numpy(device, gemm_min_robots):
    """The coarse term V Lambda^{-1} V^T x of each robot of a batch, by the tile gemm (1) or the
    per-mode reductions (16), against numpy."""
    joined, _ = batch([beam() for _ in range(3)])
    sim = ws.Simulator(joined, dt=0.01, device=device, linear_solver="fused-cg")
    P = RotatedTwoLevel(coarse_modes=20, gemm_min_robots=gemm_min_robots).build(sim.solver, sim.dt)
    assert P.restrict_by_rows is (gemm_min_robots > 3)
    X = np.random.default_rng(5).normal(size=(3, 3 * beam().num_nodes))
    P.gemm_in.assign(X.reshape(-1, 3))
    P._coarse()
    V = P.V.numpy()
    want = (X @ V / P.eigenvalues) @ V.T
    np.testing.assert_allclose(P.t2.numpy().reshape(3, -1), want, rtol=1e-10, atol=1e-12 * np.abs(want).max())


@pytest.mark.parametrize("solver", ["fused-cg", "warp-cg"])
def test_two_level_batch_matches_runs_alone(device, solver):
    """A batch of one mesh with the two-level preconditioner (coarse space shared, built from robot
    0): each robot follows its run alone (sparse LU)."""
    youngs, tensions = [2e5, 5e5, 3e5], [[0.1], [0.2], [0.0]]
    alone = [ws.Simulator(beam(E), dt=0.01, linear_solver="scipy-direct").run(0.1, tensions=u)
             for E, u in zip(youngs, tensions)]
    joined, layout = batch([beam(E) for E in youngs])
    sim = ws.Simulator(joined, dt=0.01, device=device,
                       linear_solver=make(solver, tol=1e-12, preconditioner=RotatedTwoLevel(coarse_modes=16)))
    tr = sim.run(0.1, tensions=layout.join(tensions))
    assert sim.solver.preconditioner.num_robots == 3
    for a, part in zip(alone, layout.split(tr, [beam(E) for E in youngs])):
        d = np.abs(a.positions[-1] - a.positions[0]).max()
        assert np.abs(part.positions[-1] - a.positions[-1]).max() <= 1e-8 * d


def test_configure_solver_keeps_the_state_and_rebuilds_the_solver():
    sim = ws.Simulator(beam(), dt=0.01, linear_solver=make("warp-cg", tol=1e-11))
    sim.run(0.03, tensions=[0.05])
    q = sim.positions()
    old = sim.solver
    sim.configure_solver(linear_solver=FusedCGOptions(preconditioner="block-jacobi", tol=1e-11))
    assert sim.solver is not old and sim.solver.linear_solver == "fused-cg" and sim.solver.tol == 1e-11
    np.testing.assert_array_equal(sim.positions(), q)
    sim.step([0.05])
    assert sim.solver.preconditioner.name == "block-jacobi" and sim.solver.total_iterations > 0


def test_unrolled_loop_gives_the_same_solve(device):
    """Several iterations per test of the loop condition: the iterations past convergence change
    nothing and are not counted, whichever robot converges first; the cap is kept exactly."""
    joined, layout = batch([beam(E) for E in (2e5, 3e5, 6e5)])
    sim = ws.Simulator(joined, dt=0.01, device=device, linear_solver=FusedCGOptions(tol=1e-10))
    s, m = sim.solver, sim.model
    s.prepare(sim.dt)
    sim.control.tensions.assign(np.array([0.1, 0.0, 0.2], dtype=m.np_dtype))
    s.assemble(sim.state.q, sim.state.v, sim.state.q, sim.control.tensions, sim.dt, first=True)
    def solve(unroll, cap=1000):
        x = wp.zeros_like(s.rhs)
        return FusedCG(s, s.tol, cap, unroll=unroll).solve(s.rhs, x), x.numpy()

    (its, unconverged, _), x1 = solve(1)
    unroll = 4 if its % 4 else 3  # so that the unrolled loop runs past convergence
    (its_u, unconverged_u, _), xu = solve(unroll)
    assert its_u == its and unconverged == unconverged_u == 0
    # equal up to the order of the GPU's floating-point atomics (bitwise on the cpu)
    assert np.abs(xu - x1).max() <= 1e-12 * np.abs(x1).max()
    for k in (1, unroll):
        capped, _ = solve(k, cap=its - 2)
        assert capped[0] == its - 2 and capped[1] >= 1 and capped[2] > s.tol, capped
    with pytest.raises(ws.ModelError, match="unroll"):
        FusedCG(s, s.tol, 10, unroll=0)
    with pytest.raises(ws.ModelError, match="matvec"):
        FusedCG(s, s.tol, 10, matvec="columns")
