"""Static cantilever under gravity against Timoshenko beam theory (Richardson extrapolated)."""
import numpy as np

import warpsoft as ws

L, H, E, NU, RHO, G = 0.1, 0.01, 1e6, 0.3, 1000.0, 0.0981


def tip_deflection(nz):
    mesh = ws.mesh.beam(size=(L, H, H), cells=(10 * nz, nz, nz))
    robot = ws.SoftRobot(mesh, ws.Material(E, NU, RHO), gravity=(0.0, -G, 0.0))
    robot.fix_nodes(np.flatnonzero(mesh.nodes[:, 0] < 1e-12))
    eq = robot.equilibrium()
    tip = mesh.nodes[:, 0] > L - 1e-12
    return -(eq.positions - mesh.nodes)[tip, 1].mean()


def timoshenko():
    w = RHO * G * H * H  # load per length [N/m]
    I = H ** 4 / 12
    shear = E / (2 * (1 + NU))
    kappa = 10 * (1 + NU) / (12 + 11 * NU)  # rectangular section
    return w * L ** 4 / (8 * E * I) + w * L ** 2 / (2 * kappa * shear * H * H)


def test_cantilever_converges_to_beam_theory():
    ref = timoshenko()
    levels = np.array([4, 6, 8])
    d = np.array([tip_deflection(n) for n in levels])
    err = (ref - d) / ref
    # linear tetrahedra lock in bending: too stiff, less so at each refinement
    assert np.all(err > 0) and np.all(np.diff(err) < 0)
    h = 1.0 / levels
    # the observed order p from three levels: (d6 - d4)/(d8 - d6) = (h4^p - h6^p)/(h6^p - h8^p)
    ratio = (d[1] - d[0]) / (d[2] - d[1])
    ps = np.linspace(0.5, 3.0, 25001)
    p = ps[np.argmin(np.abs((h[0] ** ps - h[1] ** ps) / (h[1] ** ps - h[2] ** ps) - ratio))]
    assert 1.2 < p < 2.5, p  # near the expected second order of the locking error
    d_inf = d[2] + (d[2] - d[1]) * h[2] ** p / (h[1] ** p - h[2] ** p)
    assert abs(d_inf - ref) / ref < 0.03, (d_inf, ref, p, err)
