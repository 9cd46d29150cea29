"""A batch of robots with different Rayleigh damping (D_k = a_k M_k + b_k K_k per robot) and
different Young's moduli: robot k of the batch follows the trajectory it follows alone with its
own (a_k, b_k), on every solver; one step matches a dense numpy implicit-Euler step built robot by
robot; the batch's linearisation has each robot's D; the fingerprint tells the batches apart."""
import numpy as np
import pytest
import scipy.sparse as sp

import warpsoft as ws
from warpsoft.sim import forces as fem
from warpsoft.sim.batch import batch
from warpsoft.solvers import make
from warpsoft.solvers.experimental import GatherAssembly

from _systems import beam

H_STEP = 0.01
#: (Young's modulus [Pa], cells, length [m], a [1/s], b [s]); robots 0 and 1 share a mesh
SPECS = [(2e5, (8, 2, 2), 0.05, 0.5, 0.01), (5e5, (8, 2, 2), 0.05, 3.0, 0.002), (3e5, (6, 1, 2), 0.04, 0.0, 0.03)]
TENSIONS = [[0.2], [0.1], [0.3]]


def robots(specs=SPECS):
    return [beam(E, cells, length, poisson=0.3, rayleigh=(a, b)) for E, cells, length, a, b in specs]


def initial_velocities(robot):
    """A smooth non-zero start (m/s): a sideways and downward swing growing along the beam, zero
    at the fixed nodes, so that both damping terms act from the first step."""
    X = robot.mesh.nodes
    s = X[:, 0] / X[:, 0].max()
    v = np.stack([0.0 * s, -0.3 * s**2, 0.2 * s**2], axis=1)
    v[robot.fixed_mask] = 0.0
    return v


def run(robot, solver, duration, u, device="cpu", velocities=None, **opts):
    sim = ws.Simulator(robot, dt=H_STEP, device=device, linear_solver=solver, initial_velocities=velocities, **opts)
    return sim.run(duration, tensions=u)


# (solver, tol, bound): the exact solvers to 1e-9 of the run alone; the iterative ones solve each step to
# a relative residual tol and must stay within 100 tol (over 20 steps); "auto" is the default solver at
# its default tolerance (1e-8 in float64)
SOLVERS = [("scipy-direct", None, 1e-9), ("cholesky", None, 1e-9), ("lagged-cholesky", 1e-10, 1e-8),
           ("scipy-lagged-lu", 1e-10, 1e-8), ("warp-cg", 1e-10, 1e-8), ("fused-cg", 1e-10, 1e-8),
           ("auto", None, 1e-6)]


@pytest.mark.parametrize("solver, tol, bound", SOLVERS)
def test_batch_of_different_damping_follows_each_robot_alone(device, solver, tol, bound):
    if solver in ("scipy-direct", "cholesky", "lagged-cholesky", "scipy-lagged-lu") and device != "cpu":
        pytest.skip("host solvers run on the cpu device")
    make_solver = (lambda: solver) if solver == "auto" else (lambda: make(solver, tol=tol))
    rs = robots()
    alone = [run(r, make_solver(), 0.2, u, device, initial_velocities(r)) for r, u in zip(rs, TENSIONS)]
    joined, layout = batch(robots())
    v0 = layout.join([initial_velocities(r) for r in rs])
    parts = layout.split(run(joined, make_solver(), 0.2, layout.join(TENSIONS), device, v0), rs)
    for k, (a, b) in enumerate(zip(alone, parts)):
        assert len(a.times) == 21
        scale = np.abs(a.positions - a.positions[0]).max()
        err = np.abs(b.positions - a.positions).max() / scale
        assert err < bound, (k, err)
        np.testing.assert_allclose(b.velocities, a.velocities, rtol=0, atol=bound * np.abs(a.velocities).max() * 10)


def test_gather_assembly_batch_follows_each_robot_alone():
    rs = robots()
    alone = [run(r, make("scipy-direct"), 0.2, u, velocities=initial_velocities(r)) for r, u in zip(rs, TENSIONS)]
    joined, layout = batch(robots())
    v0 = layout.join([initial_velocities(r) for r in rs])
    parts = layout.split(run(joined, make("scipy-direct"), 0.2, layout.join(TENSIONS), velocities=v0,
                             assembly=GatherAssembly()), rs)
    for k, (a, b) in enumerate(zip(alone, parts)):
        err = np.abs(b.positions - a.positions).max() / np.abs(a.positions - a.positions[0]).max()
        assert err < 1e-9, (k, err)


@pytest.mark.parametrize("solver", ["fused-cg", "warp-cg"])
def test_one_mesh_batch_with_rest_inverse_follows_each_robot_alone(device, solver):
    """Three robots on one mesh take the rotated rest inverse (robot 0's A_0 for all, a
    preconditioner only): with per-robot damping each still converges to its own trajectory."""
    specs = [(2e5, (8, 2, 2), 0.05, 0.5, 0.01), (5e5, (8, 2, 2), 0.05, 3.0, 0.002), (3e5, (8, 2, 2), 0.05, 0.0, 0.03)]
    rs = robots(specs)
    opts = lambda: make(solver, tol=1e-10, preconditioner="rotated-rest-inverse")
    alone = [run(r, opts(), 0.2, u, device, initial_velocities(r)) for r, u in zip(rs, TENSIONS)]
    joined, layout = batch(robots(specs))
    v0 = layout.join([initial_velocities(r) for r in rs])
    parts = layout.split(run(joined, opts(), 0.2, layout.join(TENSIONS), device, v0), rs)
    for k, (a, b) in enumerate(zip(alone, parts)):
        err = np.abs(b.positions - a.positions).max() / np.abs(a.positions - a.positions[0]).max()
        assert err < 1e-8, (k, err)


def test_the_damping_matters_over_the_run():
    """The test's power: a robot run with another robot's (a, b) leaves its own trajectory by far
    more than the tolerances above (so a batch that used one robot's damping for all would fail)."""
    E, cells, length, a, b = SPECS[1]
    own = beam(E, cells, length, poisson=0.3, rayleigh=(a, b))
    other = beam(E, cells, length, poisson=0.3, rayleigh=SPECS[0][3:])
    ta = run(own, make("scipy-direct"), 0.2, TENSIONS[1], velocities=initial_velocities(own))
    tb = run(other, make("scipy-direct"), 0.2, TENSIONS[1], velocities=initial_velocities(other))
    err = np.abs(tb.positions - ta.positions).max() / np.abs(ta.positions - ta.positions[0]).max()
    assert err > 1e-3, err


def dense_step(robot, q, v, u, h):
    """One linearised implicit-Euler step (SOFA's) of one robot in dense numpy, from its host
    forces and matrices at q: ((1 + h a) M + (h b + h^2) K) dv = h (f(q) - a M v - b K v - h K v),
    fixed DOFs held; returns v + dv (N, 3)."""
    model = robot.host_model()
    a, b = robot.rayleigh_mass, robot.rayleigh_stiffness
    M = fem.mass_matrix(model).toarray()
    K = fem.corotated_stiffness(model, q).toarray()
    f = fem.elastic_forces(model, q)["f"] + robot.external_forces() + fem.cable_forces(model, q, u)[0]
    v = v.ravel()
    A = (1.0 + h * a) * M + (h * b + h * h) * K
    rhs = h * (f.ravel() - a * (M @ v) - b * (K @ v) - h * (K @ v))
    free = robot.free_dofs
    dv = np.zeros_like(v)
    dv[free] = np.linalg.solve(A[np.ix_(free, free)], rhs[free])
    return (v + dv).reshape(-1, 3)


@pytest.mark.parametrize("assembly", [None, "gather"])
@pytest.mark.parametrize("size", [1, 3])
def test_one_step_equals_a_dense_numpy_step_per_robot(size, assembly):
    """From a bent, moving state, one step of a solo robot (size 1) or of the batch (size 3)
    equals each robot's dense numpy step with its own (a, b), to round-off."""
    rs = robots()[:size]
    q0 = [r.equilibrium(u0=[0.3]).positions for r in rs]
    v0 = [initial_velocities(r) for r in rs]
    expected = [dense_step(r, q, v, np.asarray(u), H_STEP) for r, q, v, u in zip(rs, q0, v0, TENSIONS)]
    if size == 1:
        robot, split = rs[0], lambda x: [x]
    else:
        robot, layout = batch(robots())
        split = lambda x: [x[layout.nodes(k)] for k in range(size)]
    sim = ws.Simulator(robot, dt=H_STEP, linear_solver=make("cholesky"), initial_positions=np.concatenate(q0),
                       initial_velocities=np.concatenate(v0),
                       assembly=GatherAssembly() if assembly == "gather" else None)
    sim.step(np.concatenate([np.asarray(u, dtype=float) for u in TENSIONS[:size]]))
    for k, (got, want, v) in enumerate(zip(split(sim.velocities()), expected, v0)):
        err = np.abs(got - want).max() / np.abs(want - v).max()
        assert err < 1e-10, (k, err)


def test_batch_records_per_robot_damping():
    joined, layout = batch(robots())
    np.testing.assert_array_equal(layout.rayleigh_mass, [0.5, 3.0, 0.0])
    np.testing.assert_array_equal(layout.rayleigh_stiffness, [0.01, 0.002, 0.03])
    assert joined.rayleigh_mass is None and joined.rayleigh_stiffness is None and not joined.uniform_rayleigh
    a, b = joined.rayleigh_per_node()
    for k in range(3):
        assert np.all(a[layout.nodes(k)] == SPECS[k][3]) and np.all(b[layout.nodes(k)] == SPECS[k][4])
    m = joined.host_model()
    np.testing.assert_array_equal(m.rayleigh_a.numpy(), a)
    tets = joined.mesh.tets
    np.testing.assert_array_equal(m.rayleigh_b_tet.numpy(), b[tets[:, 0]])
    # one pair for all: the joined robot has it, as before per-robot coefficients
    same, lay = batch([beam(E, c, L, poisson=0.3, rayleigh=(0.5, 0.01)) for E, c, L, _, _ in SPECS])
    assert (same.rayleigh_mass, same.rayleigh_stiffness) == (0.5, 0.01) and same.uniform_rayleigh
    np.testing.assert_array_equal(lay.rayleigh_mass, [0.5] * 3)
    with pytest.raises(ws.ModelError, match="robot 1 is itself a batch"):
        batch([robots()[0], joined])


def test_fingerprint_tells_the_damping_apart():
    fp = lambda specs: batch(robots(specs))[0].fingerprint()
    base = fp(SPECS)
    swapped = [SPECS[0][:3] + SPECS[1][3:], SPECS[1][:3] + SPECS[0][3:], SPECS[2]]
    uniform = [s[:3] + SPECS[0][3:] for s in SPECS]
    assert len({base, fp(swapped), fp(uniform)}) == 3
    assert fp(SPECS) == base  # deterministic
    # a solo robot's fingerprint: the same for the same robot, another for another (a, b)
    assert robots()[0].fingerprint() == robots()[0].fingerprint() != robots([SPECS[0][:3] + (0.5, 0.02)])[0].fingerprint()


def test_linearized_batch_has_each_robots_damping():
    """D of the joined robot's linear model is diag(a) M + diag(b) K_co: block by block each
    robot's a_k M_k + b_k K_co,k at its part of q0 (to round-off), and the solo linearisations'
    D (to the equilibrium solve's tolerance)."""
    rs = robots()
    joined, layout = batch(robots())
    u0 = np.array([0.1, 0.2, 0.15])
    lin = joined.linearize(u0)
    assert "rayleigh_mass" not in lin.info and lin.info["rayleigh_mass_per_robot"] == [0.5, 3.0, 0.0]
    q0 = lin.q0.reshape(-1, 3)
    blocks, solo = [], []
    for k, r in enumerate(rs):
        free = r.free_dofs
        model = r.host_model()
        M = fem.mass_matrix(model).tocsr()[free][:, free]
        K = fem.corotated_stiffness(model, q0[layout.nodes(k)]).tocsr()[free][:, free]
        blocks.append(r.rayleigh_mass * M + r.rayleigh_stiffness * K)
        solo.append(r.linearize(u0[k:k + 1]).D)
    D_exact = sp.block_diag(blocks).toarray()
    D = lin.D.toarray()
    assert np.abs(D - D_exact).max() <= 1e-12 * np.abs(D_exact).max()
    D_solo = sp.block_diag(solo).toarray()
    assert np.abs(D - D_solo).max() <= 1e-6 * np.abs(D_solo).max()
