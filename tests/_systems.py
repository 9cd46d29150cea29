"""Shared test systems and helpers, imported by the test modules (no tests here).

- the shared reference data: `SHARED`, `TRUNK_DIR`, `require_shared`, `shared_trunk_robot`;
- `exact`: solver options for tests that need implicit steps solved to round-off (Cholesky on the CPU);
- small beam robots: `beam` (the preconditioner, CG and initial-guess tests' beam),
  `batch_beam` and `batch_robots` (the batch and assembly tests' robots), `two_cable_beam`, `robot_and_basis`
  and `collocated_damping` (the feedback tests' two-cable beam and a dissipative gain);
- a synthetic 3-D mass-spring chain (`chain_matrices`, `make_chain`) for the linear-model and
  reduction tests (eq. 7-12);
- synthetic second-order systems for the LMI tests and the LMI benchmark (see below).

LMI systems: every generator returns ``types.SimpleNamespace`` objects with the duck-typed
interface that ``warpsoft.control.lmi`` and ``warpsoft.control.design`` use:

- ``lin``: ``M, K, D`` (scipy.sparse CSR, n x n, SPD), ``H`` (CSR, m x n; actuator force H^T u),
  ``n``, ``m``;
- ``proj``: ``Vv, Vd, Wv, Wd`` (dense, n x r_v / n x r_d, Wv^T Vv = I, Wd^T Vd = I) and
  ``W = blkdiag(Wv, Wd)`` (2n x r).

Generators: :func:`random_system` (random SPD sparse-ish M, K, Rayleigh D, random H),
:func:`spring_chain` (a fixed-free mass-spring chain), :func:`tet_beam` (a clamped 3-D linear
elastic P1 tetrahedral beam with lumped masses and "cables": the realistic sparsity for the
benchmark). Bases: :func:`modal_basis` (lowest modes of (K, M), M-orthonormal, so it is an
oblique Petrov-Galerkin pair) and :func:`random_basis` (Euclidean orthonormal, W = V).
"""
from __future__ import annotations

import os
import types
from pathlib import Path

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

import warpsoft as ws
from warpsoft.linear.linear_model import LinearModel

# ----------------------------------------------------------------------------- shared data
# CI clones the repository next to shared/, as /work/main and /work/shared (or WARPSOFT_SHARED)
SHARED = Path(os.environ.get("WARPSOFT_SHARED", Path(__file__).resolve().parents[2] / "shared"))
TRUNK_DIR = SHARED / "meshes" / "softrobots-trunk"


def require_shared():
    if not (TRUNK_DIR / "trunk.vtk").exists():
        import pytest

        pytest.skip(f"reference data not found at {TRUNK_DIR} (a user's checkout without ../shared); CI provides it")
    return TRUNK_DIR


def shared_trunk_robot(**kw):
    """The SoftRobots trunk scene of ../shared (units converted to SI) through the library's one
    trunk definition, `ws.softrobots_trunk`: uniform mass of 0.042 kg unless `kw` sets `mass` /
    `total_mass`; further `kw` (rayleigh_mass, rayleigh_stiffness, gravity, ...) go to
    `ws.trunk_robot`."""
    return ws.softrobots_trunk(require_shared(), **kw)


def exact(device):
    """Solver options for tests that need the implicit step solved to round-off: on the CPU a
    fresh sparse Cholesky factorisation every step (the default's CG stops at 1e-8); CUDA's CG
    needs a tight tolerance instead."""
    from warpsoft.solvers import Cholesky, FusedCG

    return dict(linear_solver=Cholesky()) if device == "cpu" else dict(linear_solver=FusedCG(tol=1e-12))


# ----------------------------------------------------------------------------- beam robots
def beam(young=3e5, cells=(8, 2, 2), length=0.05, poisson=0.45, rayleigh=(0.1, 0.05), density=1000.0,
         gravity=(0.0, -9.81, 0.0)):
    """The preconditioner / CG tests' cantilever beam with one pulling cable along its top
    (`rayleigh`: the damping's (mass, stiffness) coefficients)."""
    mesh = ws.mesh.beam(size=(length, 0.01, 0.01), cells=cells)
    robot = ws.SoftRobot(mesh, ws.Material(young, poisson, density), rayleigh_mass=rayleigh[0],
                         rayleigh_stiffness=rayleigh[1], gravity=gravity)
    robot.fix_nodes(np.flatnonzero(mesh.nodes[:, 0] < 1e-12))
    robot.add_cable([[-0.01, 0.008, 0.005], [0.3 * length, 0.008, 0.005], [length, 0.008, 0.005]],
                    pull_point=True, name="top")
    return robot


def batch_beam(young, cells, length=0.05):
    """The batch tests' beam (test_batch's `beam`): `beam` with another material and damping."""
    return beam(young, cells, length, poisson=0.3, rayleigh=(0.5, 0.01))


def batch_robots():
    """The batch tests' three robots (test_batch's `robots`)."""
    # the same mesh with another material, and a different mesh
    return [batch_beam(2e5, (8, 2, 2)), batch_beam(5e5, (8, 2, 2)), batch_beam(3e5, (6, 1, 2), length=0.04)]


#: the two-cable beam's length and height [m]
TWO_CABLE_L, TWO_CABLE_H = 0.05, 0.01


def two_cable_beam(cells=(8, 2, 2)):
    """The feedback tests' cantilever beam with two pulling cables, "top" and "bottom" (not frozen)."""
    L, H = TWO_CABLE_L, TWO_CABLE_H
    mesh = ws.mesh.beam(size=(L, H, H), cells=cells)
    robot = ws.SoftRobot(mesh, ws.Material(2e5, 0.35, 1000.0), rayleigh_mass=0.5, rayleigh_stiffness=0.01,
                         gravity=(0.0, -9.81, 0.0))
    robot.fix_nodes(np.flatnonzero(mesh.nodes[:, 0] < 1e-12))
    robot.add_cable([[-0.01, 0.8 * H, 0.5 * H], [0.3 * L, 0.8 * H, 0.5 * H], [L, 0.8 * H, 0.5 * H]],
                    pull_point=True, name="top")
    robot.add_cable([[-0.01, 0.2 * H, 0.5 * H], [0.3 * L, 0.2 * H, 0.5 * H], [L, 0.2 * H, 0.5 * H]],
                    pull_point=True, name="bottom")
    return robot


def robot_and_basis():
    """The feedback tests' beam with two cables (`two_cable_beam`), its linearisation and a basis of
    the cables' force directions."""
    robot = two_cable_beam()
    lin = robot.linearize([0.1, 0.1])
    Wb, _ = np.linalg.qr(lin.H.toarray().T)  # a basis of the cables' force directions (n x m)
    return robot, lin, Wb


def collocated_damping(lin, Wb, c):
    """u = u0 - c H v (projected on span H^T): dissipates energy for any c > 0."""
    Lv = -c * lin.H.toarray() @ Wb
    return np.c_[Lv, np.zeros((lin.m, Wb.shape[1]))]


# ----------------------------------------------------------------------------- mass-spring chain
def chain_matrices(N=12, lumped=False, m_cables=2, seed=0, fixed=((0, 0), (0, 1), (0, 2), ("last", 1))):
    """A 3-D mass-spring chain along a slightly curved line (SI units).

    Springs between nodes i, i+1 and i, i+2 (stiffness k_a along the spring, k_t
    across) give a K that couples the axes; a consistent (bar) or lumped mass
    matrix; Rayleigh damping; cables pulling sets of nodes. Returns the
    matrices over all 3N DOFs and the free DOF list (node 0 fixed, last node's y fixed).
    """
    rng = np.random.default_rng(seed)
    s = np.linspace(0.0, 0.2, N)  # 20 cm long
    X = np.stack([s, 0.02 * np.sin(8 * s), 0.01 * s**2 * 20], axis=1)
    nd = 3 * N
    K = np.zeros((nd, nd))
    Mf = np.zeros((nd, nd))
    for gap, ka, kt in ((1, 400.0, 40.0), (2, 60.0, 15.0)):
        for i in range(N - gap):
            j = i + gap
            e = X[j] - X[i]
            L = np.linalg.norm(e)
            e = e / L
            ke = ka * np.outer(e, e) + kt * (np.eye(3) - np.outer(e, e))
            ke *= 1.0 + 0.2 * rng.random()
            idx = np.r_[3 * i:3 * i + 3, 3 * j:3 * j + 3]
            K[np.ix_(idx, idx)] += np.block([[ke, -ke], [-ke, ke]])
            if gap == 1:
                rho = 0.02 * (1.0 + 0.3 * rng.random())  # kg per element
                me = rho / 6.0 * np.block([[2 * np.eye(3), np.eye(3)], [np.eye(3), 2 * np.eye(3)]])
                Mf[np.ix_(idx, idx)] += me
    if lumped:
        Mf = np.diag(Mf.sum(axis=1))
    fixed_dofs = sorted(3 * (N - 1 if node == "last" else node) + ax for node, ax in fixed)
    free = np.setdiff1d(np.arange(nd), fixed_dofs)
    Kf = K[np.ix_(free, free)]
    Mff = Mf[np.ix_(free, free)]
    D = 6.0 * Mff + 2e-4 * Kf  # Rayleigh [N s / m]
    n = free.size
    H = np.zeros((m_cables, n))
    pos = {g: k for k, g in enumerate(free)}
    for c in range(m_cables):
        direction = np.array([-1.0, 0.4 * (-1) ** c, 0.3 * c])
        direction /= np.linalg.norm(direction)
        for node in range(N // 2 + c, N, 2):
            for ax in range(3):
                g = 3 * node + ax
                if g in pos:
                    H[c, pos[g]] += direction[ax] * (node / N)
    q0 = X.reshape(-1)
    return dict(M=Mff, K=Kf, D=D, H=H, free=free, q0=q0, N=N)


def make_chain(N=12, lumped=False, m_cables=2, seed=0, output_nodes="tip", **kw):
    d = chain_matrices(N, lumped, m_cables, seed, **kw)
    nodes = [N - 1] if output_nodes == "tip" else output_nodes
    lin = LinearModel(sp.csr_matrix(d["M"]), sp.csr_matrix(d["K"]), sp.csr_matrix(d["D"]), sp.csr_matrix(d["H"]),
                      d["free"], d["q0"], np.zeros(m_cables), output_nodes=nodes, info={"name": "chain", "N": N})
    return lin, d


# ----------------------------------------------------------------------------- LMI systems
def make_lin(M, K, D, H):
    M, K, D, H = (sp.csr_matrix(a) for a in (M, K, D, H))
    return types.SimpleNamespace(M=M, K=K, D=D, H=H, n=M.shape[0], m=H.shape[0])


def make_proj(Vv, Vd, Wv=None, Wd=None):
    Vv = np.asarray(Vv, float)
    Vd = np.asarray(Vd, float)
    Wv = Vv if Wv is None else np.asarray(Wv, float)
    Wd = Vd if Wd is None else np.asarray(Wd, float)
    n = Vv.shape[0]
    W = np.zeros((2 * n, Wv.shape[1] + Wd.shape[1]))
    W[:n, :Wv.shape[1]] = Wv
    W[n:, Wv.shape[1]:] = Wd
    V = np.zeros_like(W)
    V[:n, :Vv.shape[1]] = Vv
    V[n:, Vv.shape[1]:] = Vd
    return types.SimpleNamespace(Vv=Vv, Vd=Vd, Wv=Wv, Wd=Wd, W=W, V=V,
                                 r_v=Vv.shape[1], r_d=Vd.shape[1], r=W.shape[1])


def _random_spd_sparse(n, rng, density, shift):
    A = sp.random(n, n, density=density, random_state=rng, data_rvs=rng.standard_normal)
    A = A @ A.T + sp.diags(shift * (1.0 + rng.random(n)))
    return sp.csr_matrix(A)


def random_system(n, m, seed=0, alpha=0.1, beta=0.05, density=0.08, k_scale=10.0):
    """Random SPD sparse-ish M (near the identity), K (scaled by k_scale), Rayleigh D, random H."""
    rng = np.random.default_rng(seed)
    M = _random_spd_sparse(n, rng, density / 2, 1.0) * (1.0 / (1.0 + density * n / 2))
    M = sp.csr_matrix(M + sp.identity(n) * 0.5)
    K = _random_spd_sparse(n, rng, density, 0.2) * k_scale
    D = alpha * M + beta * K
    H = sp.csr_matrix(rng.standard_normal((m, n)) * (rng.random((m, n)) < 0.5))
    return make_lin(M, K, D, H)


def spring_chain(n, m=2, k=100.0, mass=1.0, alpha=0.05, beta=0.002, seed=0):
    """Fixed-free chain of n unit masses and springs; m actuators pull on random pairs of masses."""
    rng = np.random.default_rng(seed)
    main = np.full(n, 2.0 * k)
    main[-1] = k
    K = sp.diags([main, -k * np.ones(n - 1), -k * np.ones(n - 1)], [0, 1, -1])
    M = sp.diags(mass * (1.0 + 0.5 * rng.random(n)))
    D = alpha * M + beta * K
    H = np.zeros((m, n))
    for i in range(m):
        a, b = sorted(rng.choice(n, 2, replace=False))
        H[i, a], H[i, b] = 1.0, -1.0      # a tendon between two masses
    return make_lin(M, K, D, H)


def _tet_box(nx, ny, nz, lx, ly, lz):
    xs, ys, zs = (np.linspace(0, L, k) for L, k in ((lx, nx), (ly, ny), (lz, nz)))
    X, Y, Z = np.meshgrid(xs, ys, zs, indexing="ij")
    pts = np.column_stack([X.ravel(), Y.ravel(), Z.ravel()])
    idx = np.arange(nx * ny * nz).reshape(nx, ny, nz)
    c = np.stack([idx[:-1, :-1, :-1], idx[1:, :-1, :-1], idx[1:, 1:, :-1], idx[:-1, 1:, :-1],
                  idx[:-1, :-1, 1:], idx[1:, :-1, 1:], idx[1:, 1:, 1:], idx[:-1, 1:, 1:]],
                 axis=-1).reshape(-1, 8)
    # six tets per hexahedron around the 0-6 diagonal (conforming)
    six = [(0, 1, 2, 6), (0, 2, 3, 6), (0, 3, 7, 6), (0, 7, 4, 6), (0, 4, 5, 6), (0, 5, 1, 6)]
    tets = np.concatenate([c[:, list(t)] for t in six])
    return pts, tets


def tet_beam(nx=3, ny=3, nz=8, size=(0.03, 0.03, 0.2), E=450e3, nu=0.45, rho=1070.0,
             alpha=0.1, beta=0.1, m=4, seed=0):
    """A 3-D P1 linear elastic beam clamped at z = 0 (lumped masses, Rayleigh damping).

    ``m`` cables pull along -z at nodes of the free end region (H rows are unit forces), so the
    actuators act where a tendon-driven trunk's cables do. n = 3 * nx * ny * (nz - 1).
    """
    rng = np.random.default_rng(seed)
    pts, tets = _tet_box(nx, ny, nz, *size)
    X = pts[tets]                                   # (T, 4, 3)
    Dm = (X[:, 1:] - X[:, :1]).transpose(0, 2, 1)   # columns x_i - x_0
    vol = np.linalg.det(Dm) / 6.0
    flip = vol < 0
    tets[flip] = tets[flip][:, [0, 2, 1, 3]]
    X = pts[tets]
    Dm = (X[:, 1:] - X[:, :1]).transpose(0, 2, 1)
    vol = np.abs(np.linalg.det(Dm)) / 6.0
    Dinv = np.linalg.inv(Dm)                        # rows: grad of shape functions 1..3
    grads = np.concatenate([-Dinv.sum(axis=1, keepdims=True), Dinv], axis=1)  # (T, 4, 3)
    T = len(tets)
    B = np.zeros((T, 6, 12))
    for a in range(4):
        gx, gy, gz = grads[:, a, 0], grads[:, a, 1], grads[:, a, 2]
        B[:, 0, 3 * a], B[:, 1, 3 * a + 1], B[:, 2, 3 * a + 2] = gx, gy, gz
        B[:, 3, 3 * a], B[:, 3, 3 * a + 1] = gy, gx
        B[:, 4, 3 * a + 1], B[:, 4, 3 * a + 2] = gz, gy
        B[:, 5, 3 * a], B[:, 5, 3 * a + 2] = gz, gx
    lam = E * nu / ((1 + nu) * (1 - 2 * nu))
    mu = E / (2 * (1 + nu))
    C = np.zeros((6, 6))
    C[:3, :3] = lam
    C[np.arange(3), np.arange(3)] += 2 * mu
    C[np.arange(3, 6), np.arange(3, 6)] = mu
    Ke = np.einsum("tia,ij,tjb->tab", B, C, B) * vol[:, None, None]
    dofs = (3 * tets[:, :, None] + np.arange(3)).reshape(T, 12)
    N = 3 * len(pts)
    rows = np.repeat(dofs, 12, axis=1).ravel()
    cols = np.tile(dofs, (1, 12)).ravel()
    Kf = sp.csr_matrix((Ke.ravel(), (rows, cols)), shape=(N, N))
    mass = np.zeros(len(pts))
    np.add.at(mass, tets.ravel(), np.repeat(rho * vol / 4.0, 4))
    free_nodes = np.where(pts[:, 2] > 1e-12)[0]
    free = (3 * free_nodes[:, None] + np.arange(3)).ravel()
    K = Kf[free][:, free]
    K = sp.csr_matrix((K + K.T) * 0.5)
    M = sp.diags(np.repeat(mass[free_nodes], 3)).tocsr()
    D = sp.csr_matrix(alpha * M + beta * K)
    n = len(free)
    # cables: pull along -z (plus a small lateral component) at nodes near the tip
    tip = free_nodes[pts[free_nodes, 2] > size[2] * 0.6]
    H = np.zeros((m, n))
    pos = {g: i for i, g in enumerate(free_nodes)}
    for i in range(m):
        node = rng.choice(tip)
        j = pos[node]
        dirn = np.array([0.2 * rng.standard_normal(), 0.2 * rng.standard_normal(), -1.0])
        H[i, 3 * j:3 * j + 3] = dirn / np.linalg.norm(dirn)
    lin = make_lin(M, K, D, H)
    lin.points = pts[free_nodes]
    return lin


def dense_A_B(lin):
    """Dense A, B of eq. (9) built from M, K, D, H with an explicit M^-1 (an independent truth, small n)."""
    M, K, D, H = (a.toarray() for a in (lin.M, lin.K, lin.D, lin.H))
    n = M.shape[0]
    Mi = np.linalg.inv(M)
    return (np.block([[-Mi @ D, -Mi @ K], [np.eye(n), np.zeros((n, n))]]),
            np.vstack([Mi @ H.T, np.zeros((n, H.shape[0]))]))


def modal_basis(lin, r_v, r_d, dense_limit=3000):
    """Lowest modes of (K, M), M-orthonormal (Phi^T M Phi = I): V = Phi, W = M Phi (W^T V = I)."""
    k = max(r_v, r_d)
    if lin.n <= dense_limit:
        w, Phi = sla.eigh(lin.K.toarray(), lin.M.toarray(), subset_by_index=[0, k - 1])
    else:
        import scipy.sparse.linalg as spla
        v0 = np.random.default_rng(0).standard_normal(lin.n)   # reproducible bases
        w, Phi = spla.eigsh(lin.K.tocsc(), k=k, M=lin.M.tocsc(), sigma=0.0, which="LM",
                            v0=v0)
        order = np.argsort(w)
        Phi = Phi[:, order]
    Phi = Phi / np.sqrt(np.einsum("ij,ij->j", Phi, lin.M @ Phi))
    Vv, Vd = Phi[:, :r_v], Phi[:, :r_d]
    return make_proj(Vv, Vd, lin.M @ Vv, lin.M @ Vd)


def random_basis(n, r_v, r_d, seed=0):
    """Random Euclidean-orthonormal bases (W = V), like a POD of random snapshots."""
    rng = np.random.default_rng(seed)
    Vv = np.linalg.qr(rng.standard_normal((n, r_v)))[0]
    Vd = np.linalg.qr(rng.standard_normal((n, r_d)))[0]
    return make_proj(Vv, Vd)


def certified_test_beam():
    """The certificates' 162-DOF test beam (E 200 kPa, Rayleigh 0.2 / 0.02, two cables near the tip)
    and a POD-like basis (3 + 3) on it: (lin, proj)."""
    lin = tet_beam(3, 3, 7, E=200e3, alpha=0.2, beta=0.02, m=2)
    return lin, pod_like_basis(lin, 3, 3)


def pod_like_basis(lin, r_v, r_d, seed=0):
    """Euclidean-orthonormal bases (W = V) of slightly perturbed lowest modes (a POD stand-in)."""
    rng = np.random.default_rng(seed)
    k = max(r_v, r_d)
    mb = modal_basis(lin, k, k)
    Phi = mb.Vv
    Phi = Phi / np.linalg.norm(Phi, axis=0)
    Vv = np.linalg.qr(Phi[:, :r_v] + 0.05 * rng.standard_normal((lin.n, r_v)) / np.sqrt(lin.n))[0]
    Vd = np.linalg.qr(Phi[:, :r_d] + 0.05 * rng.standard_normal((lin.n, r_d)) / np.sqrt(lin.n))[0]
    return make_proj(Vv, Vd)
