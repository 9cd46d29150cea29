r"""The quadratic Lyapunov functions of the certificates, and the choice of their parameters.

The family (continuous time; x = (v, d), M, K, D the linear model's matrices)::

    P(c, z_m, z_k) = s [[M, c M], [c M, (1 + z_k) K + c D + z_m M]]
    sym(P A)       = s [[-2 (D - c M), z_k K + z_m M], [z_k K + z_m M, -2 c K]]
    P B            = s [H^T; c H^T]

c [1/s], z_m [1/s^2], z_k [-], s > 0 a scale that changes no rate. Every block is a sparse
combination of M, K and D: M^-1 cancels, so the exact small reformulation of the LMI applies
unchanged (docs/theory.md). P > 0 exactly when M > 0 and its Schur complement
(1 + z_k) K + c D + z_m M - c^2 M > 0.

* The paper's P_eps (eq. 32, 37) is the member c = eps / (1 + eps), z = 0, s = 1 + eps
  (:meth:`Lyapunov.paper`): c < 1 [1/s], which caps the rate it certifies (for a lightly damped
  mode the best c is close to the mode's decay rate, and the cap c < 1 holds for any robot).
* The energy (eq. 24, 31) is c = z = 0.
* P_c (z = 0) with c in (0, inf) removes the cap. The cross terms z_m, z_k reshape V's
  displacement weight across frequencies: with stiffness-proportional damping the stiff modes are
  overdamped and their slow root tends to 1 / b, which a single c serves badly; z_k < 0 lowers
  their displacement weight.

The sampled loop (warpsoft.control.sampled) uses the same V = x^T P x.

The parameters are chosen by warpsoft.control.search.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import scipy.sparse as sp

from warpsoft.errors import InvalidEps, ModelError

__all__ = ["Lyapunov", "as_lyapunov", "system_matrices", "sampled_system"]


def system_matrices(lin):
    """(M, K, D, H) as CSR (H: m x n)."""
    M, K, D = (sp.csr_matrix(getattr(lin, k)) for k in ("M", "K", "D"))
    H = sp.csr_matrix(lin.H)
    n = M.shape[0]
    for name, A in (("M", M), ("K", K), ("D", D)):
        if A.shape != (n, n):
            raise ValueError(f"lin.{name} has shape {A.shape}, expected ({n}, {n})")
    if H.shape[1] != n:
        raise ValueError(f"lin.H has shape {H.shape}, expected (m, {n})")
    return M, K, D, H


@dataclass(frozen=True)
class Lyapunov:
    """V = x^T P x with P = scale [[M, c M], [c M, (1 + z_k) K + c D + z_m M]] (module docstring).

    c [1/s], z_m [1/s^2], z_k [-]; ``scale`` changes no rate (it is 1 + eps for the paper's P_eps).
    """

    c: float
    z_m: float = 0.0
    z_k: float = 0.0
    scale: float = 1.0
    family: str = "P_c"

    def __post_init__(self):
        for k in ("c", "z_m", "z_k", "scale"):
            if not np.isfinite(getattr(self, k)):
                raise InvalidEps(f"Lyapunov parameter {k} must be finite (got {getattr(self, k)!r})")
        if self.c < 0 or self.scale <= 0:
            raise InvalidEps(f"Lyapunov parameters need c >= 0 [1/s] and scale > 0 (got c = {self.c!r}, "
                             f"scale = {self.scale!r})")

    @classmethod
    def paper(cls, eps):
        """The paper's P_eps (eq. 32, 37): c = eps / (1 + eps) < 1, scale 1 + eps; eps = 0 is the energy."""
        if not (isinstance(eps, (int, float, np.floating, np.integer)) and np.isfinite(eps)) or eps < 0:
            raise InvalidEps(f"eps must be a finite number >= 0 (got {eps!r}); Theorem 2's V is x^T P_eps x "
                             "with eps > 0; eps = 0 is the energy design (31)")
        eps = float(eps)
        if eps == 0:
            return cls.energy()
        return cls(eps / (1.0 + eps), 0.0, 0.0, 1.0 + eps, "P_eps (paper, eq. 32)")

    @classmethod
    def energy(cls):
        """V = x^T blkdiag(M, K) x: twice the energy (eq. 24)."""
        return cls(0.0, 0.0, 0.0, 1.0, "energy (eq. 24)")

    @property
    def is_energy(self):
        return self.c == 0 and self.z_m == 0 and self.z_k == 0

    @property
    def eps(self):
        """The paper's eps of this member when it is one (c < 1, z = 0), else None."""
        if self.z_m == 0 and self.z_k == 0 and self.c < 1:
            return self.c / (1.0 - self.c)
        return None

    def as_dict(self):
        return asdict(self)

    def describe(self):
        if self.is_energy:
            return "V = x^T blkdiag(M, K) x (the energy, eq. 24)"
        if self.family.startswith("P_eps"):
            return f"V = x^T P_eps x (eq. 32) with eps = {self.eps:.6g}"
        return (f"V = x^T P x, P = [[M, c M], [c M, (1 + z_k) K + c D + z_m M]] with c = {self.c:.6g} 1/s, "
                f"z_m = {self.z_m:.6g} 1/s^2, z_k = {self.z_k:.6g}")

    # -------------------------------------------------------------- continuous-time matrices
    def K_t(self, lin):
        """The (2, 2) block without the scale: (1 + z_k) K + c D + z_m M."""
        M, K, D, _ = system_matrices(lin)
        return ((1.0 + self.z_k) * K + self.c * D + self.z_m * M).tocsr()

    def schur(self, lin):
        """K_t - c^2 M: P > 0 exactly when this (and M) is positive definite."""
        M = system_matrices(lin)[0]
        return (self.K_t(lin) - self.c ** 2 * M).tocsr()

    def P(self, lin):
        M = system_matrices(lin)[0]
        s, c = self.scale, self.c
        return (s * sp.bmat([[M, c * M], [c * M, self.K_t(lin)]])).tocsr()

    def sym_PA(self, lin):
        M, K, D, _ = system_matrices(lin)
        X = self.z_k * K + self.z_m * M
        X = X if X.nnz else None
        return (self.scale * sp.bmat([[-2.0 * (D - self.c * M), X], [X, -2.0 * self.c * K]])).tocsr()

    def PB(self, lin):
        """P B = s [H^T; c H^T] (dense 2n x m)."""
        Ht = system_matrices(lin)[3].T.toarray()
        return self.scale * np.vstack([Ht, self.c * Ht])

    def P_columns(self, lin):
        """(P[:, v] M^-1, P[:, d]) = (s [I; c I], s [c M; K_t]): for the independent assembly of P A."""
        M = system_matrices(lin)[0]
        n = M.shape[0]
        I = sp.identity(n, format="csr")
        return (self.scale * sp.vstack([I, self.c * I])).tocsr(), (self.scale * sp.vstack([self.c * M, self.K_t(lin)])).tocsr()


def as_lyapunov(p):
    """A :class:`Lyapunov` from itself or from the paper's eps (a number)."""
    if isinstance(p, Lyapunov):
        return p
    return Lyapunov.paper(p)


# ----------------------------------------------------------------------------------------------
# The sampled loop: the linearised implicit-Euler step
# ----------------------------------------------------------------------------------------------
def sampled_system(lin, h):
    """E x+ = F x + G u: the linearised implicit-Euler step at dt = h [s] with u held over the step.

    (M + h D + h^2 K) v+ = M v - h K d + h H^T u, d+ = d + h v+ (the simulator's step, linearised at
    the equilibrium), so E = [[S, 0], [-h I, I]], F = [[M, -h K], [0, I]], G = [h H^T; 0] with
    S = M + h D + h^2 K. Returns (E, F, G) (sparse, sparse, dense).
    """
    if not (np.isfinite(h) and h > 0):
        raise ModelError(f"the sampling time must be a finite number > 0 [s] (got {h!r})")
    M, K, D, H = system_matrices(lin)
    n = M.shape[0]
    I = sp.identity(n, format="csr")
    S = (M + h * D + (h * h) * K).tocsr()
    E = sp.bmat([[S, None], [-h * I, I]]).tocsr()
    F = sp.bmat([[M, -h * K], [None, I]]).tocsr()
    G = np.vstack([h * H.T.toarray(), np.zeros((n, H.shape[0]))])
    return E, F, G


