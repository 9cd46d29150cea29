"""The warp-cg preconditioners and the device-side (graph-capturable) step.

Independent truths: a rigid rotation Q of the whole robot makes every nodal rotation Q and the
step matrix exactly R A_0 R^T (lumped mass is isotropic), so the rotated rest inverse is then the
exact inverse; solutions are compared with a sparse LU; a batch's robots against their runs alone.
"""
import numpy as np
import pytest
import warp as wp

import warpsoft as ws
from warpsoft.sim.batch import batch
from warpsoft.solvers import AutoPreconditioner, BlockJacobi, FusedCG, RotatedRestInverse, WarpCG, make
from warpsoft.solvers.experimental import BlasRestInverse, HODLRRestInverse, StagedPackedRestInverse

from _systems import beam, collocated_damping, robot_and_basis

# the device-side CGs: warp.optim.linear's and the fused one (warpsoft.solvers.fused_cg)
CG_SOLVERS = ["warp-cg", "fused-cg"]


def rotation(axis, angle):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def rigidly_rotated_solver(device, storage, Q, dtype="float64"):
    """A warp-cg solver with its matrix assembled at the rest shape turned by Q (no fixed nodes,
    so that the turned robot is unconstrained like the rest one)."""
    mesh = ws.mesh.beam(size=(0.05, 0.01, 0.01), cells=(6, 2, 2))
    robot = ws.SoftRobot(mesh, ws.Material(3e5, 0.45, 1000.0), rayleigh_mass=0.1, rayleigh_stiffness=0.05)
    sim = ws.Simulator(robot, dt=0.01, device=device, dtype=dtype,
                       linear_solver=WarpCG(preconditioner=RotatedRestInverse(storage=storage)))
    s, m = sim.solver, sim.model
    s.prepare(0.01)
    q = wp.array((mesh.nodes @ Q.T + 0.01).astype(m.np_dtype), dtype=m.vec3, device=m.device)
    s.assemble(q, sim.state.v, q, sim.control.tensions, 0.01, first=True)
    return s, m


@pytest.mark.parametrize("dtype, storage", [("float64", "float64"), ("float64", "float32"), ("float32", "float32")])
def test_rotated_rest_inverse_is_exact_under_a_rigid_rotation(device, dtype, storage):
    Q = rotation([1.0, 2.0, 0.5], 1.1)
    s, m = rigidly_rotated_solver(device, storage, Q, dtype)
    P = s.preconditioner
    assert isinstance(P, RotatedRestInverse)
    R = P.R.numpy()
    np.testing.assert_allclose(R, np.broadcast_to(Q, R.shape), atol=1e-10 if dtype == "float64" else 1e-5)
    A = s.step_matrix()
    x = np.random.default_rng(0).standard_normal(A.shape[0])
    r = wp.array((A @ x).reshape(-1, 3).astype(m.np_dtype), dtype=m.vec3, device=m.device)
    z = wp.zeros_like(r)
    P.operator.matvec(r, z, z, 1.0, 0.0)
    err = np.linalg.norm(z.numpy().ravel() - x) / np.linalg.norm(x)
    # rounding the stored inverse perturbs P A = I by about eps(storage) cond(A)
    bound = 10 * np.finfo(storage if dtype == "float64" else dtype).eps * np.linalg.cond(A.toarray())
    assert err < bound, (err, bound)
    if storage == "float64":
        assert err < 1e-9


def test_dense_inverse_and_its_errors():
    rng = np.random.default_rng(1)
    B = rng.standard_normal((7, 7))
    A = B @ B.T + 7 * np.eye(7)
    np.testing.assert_allclose(RotatedRestInverse.dense_inverse(A) @ A, np.eye(7), atol=1e-12)
    with pytest.raises(ws.ModelError, match="not positive definite"):
        RotatedRestInverse.dense_inverse(-A)


@pytest.mark.parametrize("solver", CG_SOLVERS)
@pytest.mark.parametrize("preconditioner", ["block-jacobi", "rotated-rest-inverse"])
def test_warp_cg_matches_sparse_lu(device, preconditioner, solver):
    u = [0.05]
    ref = ws.Simulator(beam(), dt=0.01, linear_solver="scipy-direct").run(0.1, tensions=u)
    sim = ws.Simulator(beam(), dt=0.01, device=device,
                       linear_solver=make(solver, tol=1e-12, preconditioner=preconditioner))
    tr = sim.run(0.1, tensions=u)
    d = np.abs(ref.positions - ref.positions[0]).max()
    assert np.abs(tr.positions - ref.positions).max() < 1e-9 * d + 1e-15
    its = tr.info["linear_iterations"] / tr.info["steps"]
    if preconditioner == "rotated-rest-inverse":
        assert its < 0.25 * ws.Simulator(beam(), dt=0.01, device=device,
                                         linear_solver=make(solver, tol=1e-12, preconditioner="block-jacobi")
                                         ).run(0.1, tensions=u).info[
                                             "linear_iterations"] / tr.info["steps"]


@pytest.mark.parametrize("solver", CG_SOLVERS)
def test_device_side_step_matches_host_checked_step(device, solver):
    """The step a CUDA graph captures (CG stopped by a device-side test, counters on the device)
    gives the host-checked step's states; its iterations and step counter are counted on the device."""
    out = {}
    for device_side in (False, True):
        sim = ws.Simulator(beam(), dt=0.01, device=device, linear_solver=make(solver, tol=1e-11))
        sim.control.tensions.assign(np.array([0.05], dtype=sim.model.np_dtype))
        s = sim.solver
        s.prepare(sim.dt)
        for _ in range(6):
            s.step(sim._states[0], sim._states[1], sim.control, sim.dt, device_side=device_side)
            sim._states.reverse()
        out[device_side] = sim.positions()
        assert int(s.step_counter.numpy()[0]) == 6
        assert s.total_iterations > 6 and s.unconverged_solves == 0
    d = np.abs(out[False] - beam().mesh.nodes).max()
    assert np.abs(out[True] - out[False]).max() <= 1e-9 * d


@pytest.mark.parametrize("solver", CG_SOLVERS)
def test_device_side_step_counts_unconverged_solves_and_reports_the_failing_step(device, solver):
    limit = 2e-4  # [m/s]: gravity makes the beam faster than this within the steps
    sim = ws.Simulator(beam(), dt=0.01, device=device, max_speed=limit,
                       linear_solver=make(solver, tol=1e-12, max_iterations=2, preconditioner="block-jacobi"))
    s = sim.solver
    s.prepare(sim.dt)
    speeds = []
    for _ in range(3):
        s.step(sim._states[0], sim._states[1], sim.control, sim.dt, device_side=True)
        sim._states.reverse()
        speeds.append(np.linalg.norm(sim.velocities(), axis=1).max())
    assert s.unconverged_solves == 3
    assert s.total_iterations == 6
    first = int(np.argmax(np.array(speeds) > limit))
    assert speeds[first] > limit and s.failed_step() == first, (speeds, s.failed_step())


def test_device_side_step_refuses_host_solvers():
    lu = ws.Simulator(beam(), dt=0.01)
    with pytest.raises(ws.ModelError, match="device linear solver"):
        lu.solver.step(lu._states[0], lu._states[1], lu.control, lu.dt, device_side=True)


def feedback_beam_and_gain():
    """The beam with two cables and a stiff collocated damping gain u = u0 - c H v (as in test_feedback)."""
    robot, lin, Wb = robot_and_basis()
    return robot, lin, Wb, collocated_damping(lin, Wb, 5.0)


@pytest.mark.parametrize("solver", CG_SOLVERS)
@pytest.mark.parametrize("graph", [False, True])
def test_device_side_implicit_feedback_matches_the_host_woodbury_solve(device, graph, solver):
    """The implicit feedback's Woodbury solve as device work (captured in the graph) gives the host
    solve's trajectory and applied tensions; the exact reference is the sparse-LU host solve."""
    from warpsoft.control.feedback import StateFeedback

    robot, lin, Wb, Lg = feedback_beam_and_gain()
    q_start = robot.equilibrium([0.3, 0.1]).positions
    runs = {}
    for name, opts in (("lu", dict(linear_solver="scipy-direct")),
                       ("device", dict(device=device, linear_solver=make(solver, tol=1e-12), graph=graph))):
        sim = ws.Simulator(robot, dt=0.01, initial_positions=q_start, **opts)
        fb = StateFeedback(sim, Lg, Wb, Wb, lin.free_dofs, lin.q0, lin.u0, implicit=True)
        # with warp-cg every step's Woodbury solve is device work, captured or not
        runs[name] = sim.run(0.2, tensions=fb)
        assert (len(sim._graphs) == 2) is (graph and name == "device")
    ref, got = runs["lu"], runs["device"]
    d = np.abs(ref.positions - ref.positions[0]).max()
    assert d > 1e-4
    assert np.abs(got.positions - ref.positions).max() <= 1e-8 * d
    np.testing.assert_allclose(got.tensions, ref.tensions, atol=1e-8 * np.abs(ref.tensions).max())


@pytest.mark.parametrize("solver", CG_SOLVERS)
def test_graph_replay_matches_uncaptured_steps(device, solver):
    """The captured, replayed step (a CUDA graph, or Warp's CPU graph on the cpu device) equals the
    uncaptured one; a solver that needs the host cannot be captured, and says so."""
    with pytest.raises(ws.ModelError, match=r"graph=True needs a device linear solver \(FusedCG, WarpCG\)"):
        ws.Simulator(beam(), dt=0.01, linear_solver="scipy-direct", graph=True)
    assert ws.Simulator(beam(), dt=0.01, device=device, linear_solver=solver).graph is (device != "cpu")
    runs = {}
    for graph in (False, True):
        sim = ws.Simulator(beam(), dt=0.01, device=device, linear_solver=make(solver, tol=1e-11), graph=graph)
        runs[graph] = sim.run(0.2, tensions=lambda t, s: [0.05 + 0.05 * np.sin(20 * t)])
        assert sim.graph is graph and (len(sim._graphs) == 2) is graph
    d = np.abs(runs[False].positions - runs[False].positions[0]).max()
    assert np.abs(runs[True].positions - runs[False].positions).max() <= 1e-9 * d
    assert runs[True].info["linear_iterations"] > 0


@pytest.mark.parametrize("solver", CG_SOLVERS)
@pytest.mark.parametrize("device_side,product", [(False, "gemv"), (True, "gemv"), (True, "gemm"), (True, "packed"),
                                                 (True, "blas")])
def test_same_mesh_batch_shares_one_inverse_and_matches_runs_alone(device, device_side, product, solver):
    youngs, tensions = [2e5, 3e5, 6e5, 4e5, 5e5], [[0.1], [0.05], [0.2], [0.0], [0.15]]
    alone = [ws.Simulator(beam(E), dt=0.01, linear_solver="scipy-direct").run(0.15, tensions=u)
             for E, u in zip(youngs, tensions)]
    joined, layout = batch([beam(E) for E in youngs])
    storage = "float64" if product in ("gemm", "blas") else "float32"
    pre = BlasRestInverse(storage=storage) if product == "blas" else RotatedRestInverse(product=product,
                                                                                       storage=storage)
    sim = ws.Simulator(joined, dt=0.01, device=device, linear_solver=make(solver, tol=1e-12, preconditioner=pre))
    sim.solver.prepare(sim.dt)
    P = sim.solver.preconditioner
    assert isinstance(P, RotatedRestInverse) and P.num_robots == 5 and P.dense().shape == (3 * beam().num_nodes,) * 2
    assert P.product == product
    if device_side:
        sim.control.tensions.assign(layout.join(tensions).astype(sim.model.np_dtype))
        for _ in range(15):
            sim.solver.step(sim._states[0], sim._states[1], sim.control, sim.dt, device_side=True)
            sim._states.reverse()
        finals = [sim.positions()[layout.nodes(k)] for k in range(5)]
    else:
        tr = sim.run(0.15, tensions=layout.join(tensions))
        finals = [p.positions[-1] for p in layout.split(tr, [beam(E) for E in youngs])]
    for k, (a, q) in enumerate(zip(alone, finals)):
        d = np.abs(a.positions[-1] - a.positions[0]).max()
        assert np.abs(q - a.positions[-1]).max() <= 1e-8 * d, k


def test_mixed_batch_falls_back_to_block_jacobi():
    joined, _ = batch([beam(cells=(8, 2, 2)), beam(cells=(6, 1, 2), length=0.04)])
    sim = ws.Simulator(joined, dt=0.01, linear_solver="warp-cg")
    assert isinstance(AutoPreconditioner().build(sim.solver, 0.01), BlockJacobi)
    with pytest.raises(ws.ModelError, match="same mesh"):
        RotatedRestInverse().build(sim.solver, 0.01)
    with pytest.raises(ws.ModelError, match="preconditioner must be one of"):
        ws.Simulator(beam(), dt=0.01, linear_solver=WarpCG(preconditioner="ilu"))


def test_auto_takes_block_jacobi_above_the_dense_limit():
    sim = ws.Simulator(beam(), dt=0.01, linear_solver=WarpCG(preconditioner=AutoPreconditioner(dense_max_dofs=30)))
    sim.solver.prepare(0.01)
    assert isinstance(sim.solver.preconditioner, BlockJacobi)


@pytest.mark.parametrize("robots_per_thread,product,storage,stage_x,group",
                         [(None, "gemv", "float64", False, 1), (2, "gemv", "float64", False, 1),
                          (None, "gemm", "float64", False, 1), (None, "gemm", "float32", False, 1),
                          (None, "hodlr", "float64", False, 0), (None, "hodlr", "float64", False, 1),
                          (None, "hodlr", "float64", False, 3), (None, "hodlr", "float32", False, 1),
                          (None, "blas", "float64", False, 1), (None, "blas", "float32", False, 1),
                          (None, "packed", "float64", False, 1), (2, "packed", "float64", False, 1),
                          (None, "packed", "float64", True, 1), (2, "packed", "float64", True, 1),
                          (2, "packed", "float64", False, 4)])
def test_batched_dense_product_matches_numpy(device, robots_per_thread, product, storage, stage_x, group):
    """z_b = R_b A_0^{-1} R_b^T r_b for every robot b of a batch, whatever the grouping of robots
    per thread (2 per thread leaves a padded group of one), the tiles of the gemm product
    (8 x 2 x 4 tiles: partial tiles in both directions, 5 robots in 3 column tiles; with float32
    storage in a float64 state, its rows converted to float32 and back; "hodlr": the
    grouped products of the HODLR form's padded pieces, against the matrix that form stands for,
    `group` the most inner tiles a thread block sums (0: no split; 1: every piece split into
    single tiles)), the library GEMM ("blas": numpy's on the CPU, cuBLAS's on CUDA) or the packed
    upper-triangle blocks (8 x 8, the last one partial), with x read from global memory or
    staged in shared memory, one block or 4 per thread block (the last group partial)."""
    joined, layout = batch([beam(E) for E in (2e5, 3e5, 4e5, 5e5, 6e5)])
    sim = ws.Simulator(joined, dt=0.01, device=device, linear_solver=WarpCG(tol=1e-10))
    s, m = sim.solver, sim.model
    if product == "hodlr":
        spec = HODLRRestInverse(storage=storage, tile=(8, 2, 4), max_k_tiles=group)
    elif product == "blas":
        spec = BlasRestInverse(storage=storage)
    elif product == "packed" and (stage_x or group > 1):
        spec = StagedPackedRestInverse(storage=storage, robots_per_thread=robots_per_thread, packed_block=8,
                                       stage_x=stage_x, blocks_per_group=group)
    else:
        spec = RotatedRestInverse(storage=storage, robots_per_thread=robots_per_thread, product=product,
                                  tile=(8, 2, 4), packed_block=8)
    P = s.preconditioner = s.linear.preconditioner = spec.build(s, sim.dt)
    assert P.product == product
    if product == "hodlr":  # the split made as many problems as the pieces have inner tiles
        problems = sum(len(a) for _, (a, *_), *_ in P.hodlr_launches)
        tiles = sum(int(k.numpy().sum()) for _, (_, _, k, _), *_ in P.hodlr_launches)
        assert problems == tiles if group == 1 else problems < tiles
    sim.run(0.05, tensions=[0.2, 0.1, 0.0, 0.3, 0.05])  # bent: the nodal rotations are not the identity
    R = P.R.numpy()
    assert np.abs(R - np.eye(3)).max() > 1e-3
    r = np.random.default_rng(3).standard_normal((m.num_nodes, 3))
    y = np.random.default_rng(4).standard_normal((m.num_nodes, 3))
    z = wp.zeros(m.num_nodes, dtype=m.vec3, device=m.device)
    P.operator.matvec(wp.array(r, dtype=m.vec3, device=m.device), wp.array(y, dtype=m.vec3, device=m.device),
                      z, 2.0, 0.5)
    A0inv = P.dense()
    assert A0inv.shape == (3 * beam().num_nodes,) * 2 and 3 * beam().num_nodes % 8 != 0
    np.testing.assert_array_equal(A0inv, A0inv.T)
    n = A0inv.shape[0] // 3
    for b in range(5):
        sl = layout.nodes(b)
        rt = np.einsum("nji,nj->ni", R[sl], r[sl]).ravel()
        ref = 2.0 * np.einsum("nij,nj->ni", R[sl], (A0inv @ rt).reshape(n, 3)) + 0.5 * y[sl]
        if storage == "float64":
            np.testing.assert_allclose(z.numpy()[sl], ref, rtol=1e-10, atol=1e-12 * np.abs(ref).max())
        else:  # the rows rounded to float32, float32 sums: the forward-error bound's scale
            bound = 2.0 * np.einsum("nij,nj->ni", np.abs(R[sl]), (np.abs(A0inv) @ np.abs(rt)).reshape(n, 3))
            assert np.all(np.abs(z.numpy()[sl] - ref) <= 1e-5 * bound), b


def test_gemm_product_converts_other_storage_types_and_auto_picks_it_for_large_batches():
    joined, _ = batch([beam() for _ in range(3)])
    sim = ws.Simulator(joined, dt=0.01, linear_solver="warp-cg")
    s, h = sim.solver, sim.dt
    assert RotatedRestInverse(storage="float32", product="gemm").build(s, h).gemm_cast is not None
    assert RotatedRestInverse(storage="float64", product="gemm").build(s, h).gemm_cast is None
    assert RotatedRestInverse(storage="float64", gemm_min_robots=3).build(s, h).product == "gemm"
    assert RotatedRestInverse(storage="float64", gemm_min_robots=4).build(s, h).product == "gemv"
    assert RotatedRestInverse(storage="float32", gemm_min_robots=3).build(s, h).product == "gemm"
    assert RotatedRestInverse(storage="float32", gemm_min_robots=4).build(s, h).product == "gemv"
    single = ws.Simulator(beam(), dt=0.01, linear_solver="fused-cg")
    assert RotatedRestInverse().build(single.solver, single.dt).product == "packed"


def test_preconditioner_options_are_checked_and_reach_the_gemm_product(device):
    """The preconditioner's options reach the object built (tile and threads of the gemm product,
    whose batch run then matches the default tiles' to the solve's tolerance); unknown names
    fail."""
    joined, layout = batch([beam(E) for E in (2e5, 3e5, 4e5)])
    runs = {}
    for tile, threads in (((64, 64, 32), 128), ((8, 16, 8), 32)):
        pre = RotatedRestInverse(product="gemm", storage="float64", tile=tile, block_dim=threads)
        sim = ws.Simulator(joined, dt=0.01, device=device, linear_solver=FusedCG(tol=1e-10, preconditioner=pre))
        runs[tile] = sim.run(0.05, tensions=layout.join([[0.2], [0.1], [0.3]])).positions
        P = sim.solver.preconditioner
        assert P.product == "gemm" and P.tile == tile and P.block_dim == threads
    d = np.abs(runs[(64, 64, 32)][-1] - runs[(64, 64, 32)][0]).max()
    assert np.abs(runs[(8, 16, 8)] - runs[(64, 64, 32)]).max() <= 1e-7 * d
    with pytest.raises(TypeError, match="tiles"):
        RotatedRestInverse(tiles=(8, 8, 8))
    with pytest.raises(TypeError, match="takes no arguments"):
        BlockJacobi(tile=(8, 8, 8))


@pytest.mark.parametrize("max_k_tiles", [None, 1, 3, 4, 100])
def test_grouped_problems_cover_each_inner_range_once(max_k_tiles):
    """Each problem's inner range [0, rows) is cut into contiguous parts of at most max_k_tiles
    tiles (near-equal), which read A's and B's matching columns and rows and add into the same
    output columns."""
    from warpsoft.kernels.preconditioner_products import grouped_problems

    a_col, c_col, rows, tk = [0, 40, 120], [7, 3, 11], 40, 4  # 10 tiles per problem
    a, b, k, c = grouped_problems(a_col, c_col, rows, tk, max_k_tiles)
    for p, (a0, c0) in enumerate(zip(a_col, c_col)):
        mine = np.flatnonzero(b // rows == p)
        starts = b[mine] - p * rows
        np.testing.assert_array_equal(a[mine], a0 + starts)
        np.testing.assert_array_equal(c[mine], c0)
        covered = np.concatenate([np.arange(s, s + tk * kk) for s, kk in zip(starts, k[mine])])
        np.testing.assert_array_equal(np.sort(covered), np.arange(rows))
        assert k[mine].max() <= (max_k_tiles or 10) and k[mine].max() - k[mine].min() <= 1
    with pytest.raises(ValueError, match="multiple of tile_k"):
        grouped_problems(a_col, c_col, 42, tk)
