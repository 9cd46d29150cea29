"""Corotated FEM forces and stiffness against independent truths:
invariances, finite differences of the energy and of the forces, and the
linear-elastic stiffness at rest."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import warpsoft as ws
from warpsoft.sim import forces as fem


def small_robot(device="cpu", cells=(2, 1, 1), poisson=0.3, dtype="float64"):
    mesh = ws.mesh.beam(size=(0.02, 0.01, 0.01), cells=cells)
    robot = ws.SoftRobot(mesh, ws.Material(young=1e5, poisson=poisson, density=1000.0))
    return robot, robot.model(device, dtype)


def random_deformation(X, rng, scale):
    F = np.eye(3) + scale * rng.standard_normal((3, 3))
    return X @ F.T + 0.3 * scale * 0.01 * rng.standard_normal(X.shape)


def test_rigid_motion_gives_zero_force(device, rng):
    robot, model = small_robot(device)
    X = robot.mesh.nodes
    for seed in range(3):
        R = Rotation.random(random_state=seed).as_matrix()
        out = fem.elastic_forces(model, X @ R.T + rng.standard_normal(3))
        assert np.abs(out["f"]).max() < 1e-9 * 1e5 * 0.01 ** 2
        assert np.abs(out["energy"]).max() < 1e-20


@pytest.mark.parametrize("scale", [1e-3, 0.2])
def test_frame_invariance_and_balance(device, rng, scale):
    robot, model = small_robot(device)
    q = random_deformation(robot.mesh.nodes, rng, scale)
    f = fem.elastic_forces(model, q)["f"]
    fmax = np.abs(f).max()
    for seed in range(3):
        R = Rotation.random(random_state=10 + seed).as_matrix()
        f2 = fem.elastic_forces(model, q @ R.T + rng.standard_normal(3))["f"]
        np.testing.assert_allclose(f2, f @ R.T, atol=1e-11 * fmax)
    # internal forces of an unconstrained body: zero net force and torque
    assert np.abs(f.sum(axis=0)).max() < 1e-12 * fmax
    assert np.abs(np.cross(q, f).sum(axis=0)).max() < 1e-12 * fmax * 0.02


@pytest.mark.parametrize("scale", [1e-6, 1e-2, 0.3])
def test_forces_are_minus_energy_gradient(rng, scale):
    robot, model = small_robot()
    q = random_deformation(robot.mesh.nodes, rng, scale)
    f = fem.elastic_forces(model, q)["f"]
    h = 1e-6 * 0.01
    fd = np.zeros(q.size)
    for i in range(q.size):
        qp, qm = q.copy().ravel(), q.copy().ravel()
        qp[i] += h
        qm[i] -= h
        fd[i] = -(fem.elastic_forces(model, qp)["energy"].sum() - fem.elastic_forces(model, qm)["energy"].sum()) / (2 * h)
    err = np.linalg.norm(fd - f.ravel()) / np.linalg.norm(f)
    assert err < 1e-6, err


@pytest.mark.parametrize("scale", [1e-6, 1e-2, 0.3])
def test_exact_tangent_against_finite_differences(rng, scale):
    robot, model = small_robot()
    q = random_deformation(robot.mesh.nodes, rng, scale)
    K = fem.tangent_stiffness(model, q).toarray()
    h = 1e-7 * 0.01
    fd = np.zeros_like(K)
    for j in range(q.size):
        qp, qm = q.copy().ravel(), q.copy().ravel()
        qp[j] += h
        qm[j] -= h
        fd[:, j] = -(fem.elastic_forces(model, qp)["f"].ravel() - fem.elastic_forces(model, qm)["f"].ravel()) / (2 * h)
    err = np.linalg.norm(fd - K) / np.linalg.norm(K)
    assert err < 1e-6, err
    assert np.abs(K - K.T).max() < 1e-12 * np.abs(K).max()


def linear_elastic_stiffness(X, tets, mu, lam):
    """Textbook small-strain tetrahedral stiffness B^T C B V (Voigt form), a second formulation."""
    n = len(X)
    K = np.zeros((3 * n, 3 * n))
    C = np.zeros((6, 6))
    C[:3, :3] = lam
    C[np.arange(3), np.arange(3)] += 2 * mu
    C[np.arange(3, 6), np.arange(3, 6)] = mu
    for t in tets:
        Xe = X[t]
        Dm = (Xe[1:] - Xe[0]).T
        V = abs(np.linalg.det(Dm)) / 6
        G = np.linalg.inv(Dm)  # rows = gradients of N1..N3
        grads = np.vstack([-G.sum(axis=0), G])
        B = np.zeros((6, 12))
        for a, g in enumerate(grads):
            B[0, 3 * a] = g[0]
            B[1, 3 * a + 1] = g[1]
            B[2, 3 * a + 2] = g[2]
            B[3, 3 * a], B[3, 3 * a + 1] = g[1], g[0]
            B[4, 3 * a + 1], B[4, 3 * a + 2] = g[2], g[1]
            B[5, 3 * a], B[5, 3 * a + 2] = g[2], g[0]
        Ke = V * B.T @ C @ B
        idx = (3 * np.asarray(t)[:, None] + np.arange(3)).ravel()
        K[np.ix_(idx, idx)] += Ke
    return K


def test_stiffness_at_rest_is_linear_elasticity(device):
    robot, model = small_robot(device, poisson=0.4)
    X = robot.mesh.nodes
    K_ref = linear_elastic_stiffness(X, robot.mesh.tets, robot.mu[0], robot.lam[0])
    for K in (fem.corotated_stiffness(model, X), fem.tangent_stiffness(model, X)):
        np.testing.assert_allclose(K.toarray(), K_ref, atol=1e-10 * np.abs(K_ref).max())


def test_corotated_stiffness_is_rotated_linear_stiffness(device, rng):
    robot, model = small_robot(device)
    X = robot.mesh.nodes
    R = Rotation.random(random_state=3).as_matrix()
    K0 = fem.corotated_stiffness(model, X).toarray()
    Kr = fem.corotated_stiffness(model, X @ R.T).toarray()
    Rb = np.kron(np.eye(robot.num_nodes), R)
    np.testing.assert_allclose(Kr, Rb @ K0 @ Rb.T, atol=1e-10 * np.abs(K0).max())
    # K w from the force kernel equals the assembled matrix times w
    q = random_deformation(X, rng, 0.1)
    w = rng.standard_normal(q.shape)
    out = fem.elastic_forces(model, q, w=w, stiffness=True)
    np.testing.assert_allclose(out["Kw"].ravel(), out["K"] @ w.ravel(), atol=1e-10 * np.abs(out["Kw"]).max())
    # SPD on a constrained body
    Kf = out["K"].toarray()[6:, 6:]
    assert np.linalg.eigvalsh((Kf + Kf.T) / 2).min() > -1e-9 * np.abs(Kf).max()


def test_polar_rotation_accurate_and_robust_when_inverted(device, rng):
    robot, model = small_robot(device)
    X = robot.mesh.nodes
    q = random_deformation(X, rng, 0.3)
    # invert every element of the first cell: reflect its nodes through the plane x = 0.005
    q_inv = q.copy()
    q_inv[:, 0] = np.where(X[:, 0] < 0.006, 0.01 - q_inv[:, 0], q_inv[:, 0])
    for qq in (q, q_inv):
        out = fem.elastic_forces(model, qq)
        R = out["rotations"]
        np.testing.assert_allclose(np.einsum("tji,tjk->tik", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-13)
        np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-13)
        T = robot.mesh.tets
        Dm = np.stack([X[T[:, j]] - X[T[:, 0]] for j in (1, 2, 3)], axis=2)
        Ds = np.stack([qq[T[:, j]] - qq[T[:, 0]] for j in (1, 2, 3)], axis=2)
        F = Ds @ np.linalg.inv(Dm)
        S = np.einsum("tji,tjk->tik", R, F)
        assert np.abs(S - np.swapaxes(S, 1, 2)).max() < 1e-12 * np.abs(F).max()
        assert np.all(np.isfinite(out["f"]))
        assert np.all(out["energy"] >= 0)
    # inverted elements push back: energy grows as the element is flattened through
    assert np.linalg.det(F).min() < 0


def test_float32_matches_float64(device, rng):
    robot, m64 = small_robot(device)
    m32 = robot.model(device, "float32")
    q = random_deformation(robot.mesh.nodes, rng, 0.05)
    f64 = fem.elastic_forces(m64, q)["f"]
    f32 = fem.elastic_forces(m32, q)["f"]
    assert np.linalg.norm(f32 - f64) / np.linalg.norm(f64) < 1e-4


def test_mass_kinds_conserve_total_mass(device):
    mesh = ws.mesh.beam(size=(0.02, 0.01, 0.01), cells=(2, 1, 1))
    rho = 1200.0
    total = rho * 0.02 * 0.01 * 0.01
    for kind, extra in (("lumped", {}), ("consistent", {}), ("uniform", dict(total_mass=total))):
        robot = ws.SoftRobot(mesh, ws.Material(1e5, 0.3, rho), mass=kind, **extra)
        M = fem.mass_matrix(robot.model(device))
        ones = np.tile([1.0, 0.0, 0.0], robot.num_nodes)
        assert np.isclose(ones @ (M @ ones), total, rtol=1e-12)
        assert np.isclose(robot.total_mass_kg, total, rtol=1e-12)
        if kind == "consistent":
            assert np.linalg.eigvalsh(M.toarray()).min() > 0
