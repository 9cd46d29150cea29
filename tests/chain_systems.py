"""A synthetic 3-D mass-spring chain for the linear-model and reduction tests (eq. 7-12)."""
import numpy as np
import scipy.sparse as sp

from warpsoft.linear_model import LinearModel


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
