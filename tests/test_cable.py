"""Cables: kernel forces against the host formulation H^T u, H against finite
differences of the length, bending direction, and the pull-point reaction."""
import numpy as np
import pytest

import warpsoft as ws
from warpsoft.sim import forces as fem

L, H = 0.05, 0.01


def beam(pull_point=True):
    mesh = ws.mesh.beam(size=(L, H, H), cells=(10, 2, 2))
    robot = ws.SoftRobot(mesh, ws.Material(2e5, 0.3, 1000.0), gravity=(0.0, 0.0, 0.0))
    robot.fix_nodes(np.flatnonzero(mesh.nodes[:, 0] < 1e-12))
    pts = np.c_[np.linspace(0.2 * L, L, 9), np.full(9, 0.8 * H), np.full(9, 0.5 * H)]
    if pull_point:
        pts = np.vstack([[-0.01, 0.8 * H, 0.5 * H], pts])
    robot.add_cable(pts, pull_point=pull_point, name="top")
    return robot


def test_kernel_force_is_HT_u_and_H_is_minus_length_gradient(device, rng):
    robot = beam()
    model = robot.model(device)
    q = robot.mesh.nodes + 1e-3 * rng.standard_normal(robot.mesh.nodes.shape)
    u = 0.7
    f, length = fem.cable_forces(model, q, [u])
    Hq = robot.actuation_matrix(q)
    np.testing.assert_allclose(f.ravel(), Hq.T @ [u], atol=1e-12)
    np.testing.assert_allclose(length, robot.cable_lengths(q), rtol=1e-12)
    eps = 1e-7
    g = np.zeros(q.size)
    for i in np.flatnonzero(np.abs(Hq[0]) > 0):
        qp, qm = q.copy().ravel(), q.copy().ravel()
        qp[i] += eps
        qm[i] -= eps
        g[i] = (robot.cable_lengths(qp)[0] - robot.cable_lengths(qm)[0]) / (2 * eps)
    np.testing.assert_allclose(Hq[0], -g, atol=1e-7)


def test_length_hessian_against_finite_differences(rng):
    robot = beam()
    cab = robot.cables[0]
    q = robot.mesh.nodes + 1e-3 * rng.standard_normal(robot.mesh.nodes.shape)
    Hs = cab.length_hessian(q).toarray()
    eps = 1e-7
    cols = np.flatnonzero(np.abs(Hs).sum(axis=0) > 0)
    for j in cols[:12]:
        qp, qm = q.copy().ravel(), q.copy().ravel()
        qp[j] += eps
        qm[j] -= eps
        fd = (cab.length_gradient(qp).ravel() - cab.length_gradient(qm).ravel()) / (2 * eps)
        np.testing.assert_allclose(Hs[:, j], fd, atol=1e-6 * np.abs(Hs).max())


def test_net_cable_force_is_the_pull_point_reaction(device):
    robot = beam()
    model = robot.model(device)
    q = robot.mesh.nodes
    u = 0.25
    f, _ = fem.cable_forces(model, q, [u])
    pts = robot.cables[0].positions(q)
    t = (pts[0] - pts[1]) / np.linalg.norm(pts[0] - pts[1])
    np.testing.assert_allclose(f.sum(axis=0), u * t, atol=1e-14)
    # a cable with every point embedded exerts no net force on the body
    robot2 = beam(pull_point=False)
    f2, _ = fem.cable_forces(robot2.model(device), q, [u])
    assert np.abs(f2.sum(axis=0)).max() < 1e-14


def test_cable_bends_the_beam_towards_its_side():
    robot = beam()
    eq = robot.equilibrium(u0=[0.05])
    tip = robot.mesh.nodes[:, 0] > L - 1e-12
    dy = (eq.positions - robot.mesh.nodes)[tip, 1].mean()
    assert dy > 1e-4  # the cable runs at y = 0.8 H, above the neutral axis at y = 0.5 H
    # equilibrium and linear response are consistent: a tension twice as small bends about half as much
    dy_half = (robot.equilibrium(u0=[0.025]).positions - robot.mesh.nodes)[tip, 1].mean()
    assert 0.45 < dy_half / dy < 0.55


def test_outside_points_are_mapped_and_reported():
    mesh = ws.mesh.beam(size=(L, H, H), cells=(10, 2, 2))
    robot = ws.SoftRobot(mesh, ws.Material(2e5, 0.3, 1000.0))
    c = robot.add_cable([[0.01, H + 2e-4, 0.005], [0.03, 0.005, 0.005]], name="graze")
    assert c == 0
    assert robot.cables[0].distance[0] == pytest.approx(2e-4, rel=1e-6)
    assert any("outside the mesh" in r for r in robot.report)
    # the embedded point reproduces the given rest point exactly
    np.testing.assert_allclose(robot.cables[0].positions(mesh.nodes), robot.cables[0].rest, atol=1e-15)
