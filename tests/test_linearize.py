"""Linearisation (eq. 7-9): K, D, H against finite differences of the nonlinear
forces, the linear response against the nonlinear one to first order, and the
cantilever's first bending frequency against beam theory."""
import numpy as np
import pytest
import scipy.sparse.linalg as spla

import warpsoft as ws
from warpsoft.sim import forces as fem
from warpsoft.linear.equilibrium import residual

from _systems import shared_trunk_robot

L, H = 0.05, 0.01


def cable_beam(gravity=(0.0, -9.81, 0.0)):
    mesh = ws.mesh.beam(size=(L, H, H), cells=(8, 2, 2))
    robot = ws.SoftRobot(mesh, ws.Material(2e5, 0.35, 1000.0), rayleigh_mass=0.5, rayleigh_stiffness=0.02,
                         gravity=gravity)
    robot.fix_nodes(np.flatnonzero(mesh.nodes[:, 0] < 1e-12))
    robot.add_cable([[-0.01, 0.8 * H, 0.5 * H], [0.2 * L, 0.8 * H, 0.5 * H], [0.6 * L, 0.8 * H, 0.5 * H],
                     [L, 0.8 * H, 0.5 * H]], pull_point=True, name="top")
    robot.add_cable([[0.1 * L, 0.2 * H, 0.3 * H], [L, 0.2 * H, 0.3 * H]], name="bottom")
    return robot


@pytest.mark.parametrize("u0", [None, [0.2, 0.1]])
def test_K_D_H_against_finite_differences(u0):
    robot = cable_beam()
    lin = robot.linearize(u0)
    u = lin.u0
    q0 = lin.q0.reshape(-1, 3)
    free = lin.free_dofs
    h = 1e-7 * L
    n = lin.n
    K_fd = np.zeros((n, n))
    H_fd = np.zeros((robot.num_cables, n))
    for j, dof in enumerate(free):
        qp, qm = q0.copy().ravel(), q0.copy().ravel()
        qp[dof] += h
        qm[dof] -= h
        K_fd[:, j] = -(residual(robot, qp, u).ravel()[free] - residual(robot, qm, u).ravel()[free]) / (2 * h)
        H_fd[:, j] = -(robot.cable_lengths(qp) - robot.cable_lengths(qm)) / (2 * h)
    K = lin.K.toarray()
    assert np.linalg.norm(K - K_fd) / np.linalg.norm(K) < 1e-6
    assert np.linalg.norm(lin.H.toarray() - H_fd) / np.linalg.norm(H_fd) < 1e-6
    # D: derivative of minus the damping force a M v + b K_co(q0) v that the step applies
    model = robot.host_model()
    M = fem.mass_matrix(model).tocsr()
    D_fd = np.zeros((n, n))
    for j, dof in enumerate(free):
        v = np.zeros(q0.size)
        v[dof] = 1.0
        Kv = fem.elastic_forces(model, q0, w=v.reshape(-1, 3))["Kw"].ravel()
        D_fd[:, j] = (robot.rayleigh_mass * (M @ v) + robot.rayleigh_stiffness * Kv)[free]
    assert np.linalg.norm(lin.D.toarray() - D_fd) / np.linalg.norm(D_fd) < 1e-12
    # with pretension, K holds the cable term u0 d^2l/dq^2: large enough that the
    # finite-difference agreement above checks it
    if u0 is not None:
        K_el = fem.tangent_stiffness(model, q0).tocsr()[free][:, free].toarray()
        assert np.linalg.norm(K - K_el) / np.linalg.norm(K) > 1e-4


def linear_implicit_euler(lin, du, h, steps):
    """Backward Euler on the linear model (eq. 7): displacement history (steps+1, n)."""
    A = (lin.M + h * lin.D + h * h * lin.K).tocsc()
    lu = spla.splu(A)
    v = np.zeros(lin.n)
    d = np.zeros(lin.n)
    out = [d.copy()]
    f = lin.H.T @ du
    for _ in range(steps):
        v = lu.solve(lin.M @ v - h * (lin.K @ d) + h * f)
        d = d + h * v
        out.append(d.copy())
    return np.array(out)


def test_linear_response_matches_nonlinear_to_first_order():
    robot = cable_beam()
    u0 = np.array([0.1, 0.0])
    lin = robot.linearize(u0)
    h, steps = 0.01, 20
    errs = []
    for amp in (0.02, 0.01):
        du = np.array([amp, 0.0])
        sim = ws.Simulator(robot, dt=h, initial_positions=lin.q0.reshape(-1, 3), newton_iterations=20)
        tr = sim.run(h * steps, tensions=u0 + du)
        d_nl = (tr.positions - lin.q0.reshape(-1, 3)).reshape(len(tr.times), -1)[:, lin.free_dofs]
        d_lin = linear_implicit_euler(lin, du, h, steps)
        errs.append(np.linalg.norm(d_nl - d_lin) / np.linalg.norm(d_lin))
    assert errs[0] < 0.05
    assert 0.35 < errs[1] / errs[0] < 0.65, errs  # the error is second order in the amplitude


def test_trunk_stiffness_is_spd_at_equilibrium():
    robot = shared_trunk_robot()
    lin = robot.linearize()
    assert lin.n == 3 * (709 - 86)
    assert abs(lin.K - lin.K.T).max() <= 1e-12 * abs(lin.K).max()
    lam = spla.eigsh(lin.K, k=3, M=lin.M, sigma=0.0, which="LM", return_eigenvectors=False)
    assert lam.min() > 0
    f1 = np.sqrt(lam.min()) / (2 * np.pi)
    assert 0.1 < f1 < 100  # a soft trunk: its first mode is a few hertz


def first_frequency(nz, length=0.1, height=0.01, E=1e6, nu=0.3, rho=1000.0):
    mesh = ws.mesh.beam(size=(length, height, height), cells=(10 * nz, nz, nz))
    robot = ws.SoftRobot(mesh, ws.Material(E, nu, rho), gravity=(0.0, 0.0, 0.0))
    robot.fix_nodes(np.flatnonzero(mesh.nodes[:, 0] < 1e-12))
    lin = robot.linearize()
    lam = spla.eigsh(lin.K, k=1, M=lin.M, sigma=0.0, which="LM", return_eigenvectors=False)
    return np.sqrt(lam[0])


def test_cantilever_first_frequency_converges_to_beam_theory():
    Lb, Hb, E, nu, rho = 0.1, 0.01, 1e6, 0.3, 1000.0
    I, A = Hb ** 4 / 12, Hb * Hb
    w_bend = 1.8751 ** 2 * np.sqrt(E * I / (rho * A * Lb ** 4))
    kappa = 10 * (1 + nu) / (12 + 11 * nu)
    w_shear = np.pi / (2 * Lb) * np.sqrt(kappa * E / (2 * (1 + nu)) / rho)
    ref = 1.0 / np.sqrt(1.0 / w_bend ** 2 + 1.0 / w_shear ** 2)  # Dunkerley: bending with shear flexibility
    levels = np.array([4, 6, 8])
    w = np.array([first_frequency(n) for n in levels])
    err = (w - ref) / ref
    assert np.all(err > 0) and np.all(np.diff(err) < 0)  # locking: too stiff, less so when refined
    h = 1.0 / levels
    ratio = (w[1] - w[0]) / (w[2] - w[1])
    ps = np.linspace(0.5, 3.0, 25001)
    p = ps[np.argmin(np.abs((h[0] ** ps - h[1] ** ps) / (h[1] ** ps - h[2] ** ps) - ratio))]
    w_inf = w[2] + (w[2] - w[1]) * h[2] ** p / (h[1] ** p - h[2] ** p)
    assert abs(w_inf - ref) / ref < 0.03, (w_inf, ref, err, p)


def test_bad_linearisation_requests():
    robot = cable_beam()
    with pytest.raises(ws.ModelError, match="u0"):
        robot.linearize([1.0])
    mesh = ws.mesh.beam(size=(L, H, H), cells=(4, 1, 1))
    free = ws.SoftRobot(mesh, ws.Material(2e5, 0.3, 1000.0))
    with pytest.raises(ws.ModelError, match="no node is fixed"):
        free.linearize()
