"""Reductors (pyMOR style): each takes data and returns a :class:`Projection` holding the
bases (paper section III-A); ``Projection.reduce(lin)`` gives the :class:`ReducedModel`.

* :func:`pod` - proper orthogonal decomposition of velocity and displacement
  snapshots (:class:`Snapshots`), separately, in the Euclidean or the mass
  inner product (eq. 17-23).
* :func:`modal` - the lowest eigenmodes of (K, M).
* :func:`sobt` - second-order balanced truncation (Chahlaoui et al. 2006 /
  Reis & Stykel 2008, the paper's ref. [17] family), dense for small n, or
  through pyMOR (optional extra) for large sparse models.

SI units: the bases are dimensionless; snapshots are in m/s (velocities) and m
(displacements); times in s; inputs in N.

Example::

    from warpsoft.reduction import Snapshots, pod, modal, sobt
    snaps = Snapshots(V, D, times, labels)          # (n, s) each, free DOFs
    proj = pod(snaps, r_v=3, r_d=3)                  # or tol=1e-3, inner_product="mass", M=lin.M
    rom = proj.reduce(lin)                           # dense A_r, B_r, C_r
    t = np.linspace(0, 2, 2001)
    err = rom.step_response(t, input_index=0, method="trapezoid").y \\
        - lin.step_response(t, input_index=0).y      # same scheme: the reduction error alone
    xi0 = proj.project(x0); x = proj.lift(xi)        # eq. (19) and (21)
"""
from __future__ import annotations

import warnings

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from warpsoft.errors import ReductionError
from warpsoft.linear.linear_model import LinearModel
from warpsoft.reduction.projection import Projection
from warpsoft.reduction.snapshots import Snapshots

__all__ = ["pod", "modal", "sobt"]


# ============================================================================ helpers
def _sign_fix(V):
    """Make the largest-magnitude entry of every column positive (reproducible bases)."""
    if V.size == 0:
        return V
    idx = np.argmax(np.abs(V), axis=0)
    s = np.sign(V[idx, np.arange(V.shape[1])])
    s[s == 0] = 1.0
    return V * s


def _orthonormalize(V, M=None):
    """Re-orthonormalise the columns of V in the Euclidean or the M inner product
    (V <- V R^-1 with R^T R = V^T G V; keeps the span and, for nearly orthonormal V, the columns)."""
    for _ in range(2):
        G = V.T @ (V if M is None else M @ V)
        G = 0.5 * (G + G.T)
        R = sla.cholesky(G, lower=False)
        V = sla.solve_triangular(R, V.T, trans="T", lower=False).T
    return V


def _pair(value, name):
    if value is None:
        return None, None
    if np.ndim(value) == 0:
        return value, value
    value = tuple(value)
    if len(value) != 2:
        raise ReductionError(f"{name} must be a scalar or a (velocity, displacement) pair, got {value!r}")
    return value


def _check_rank_arg(r, name):
    if r is None:
        raise ReductionError(f"{name} is required when tol is not given")
    if isinstance(r, (bool, np.bool_)) or not float(r).is_integer():
        raise ReductionError(f"{name} must be a positive integer, got {r!r}")
    r = int(r)
    if r < 1:
        raise ReductionError(f"{name} must be >= 1, got {r}")
    return r


def _get_mass(M, n):
    if M is None:
        raise ReductionError("inner_product='mass' needs the mass matrix: pass M=lin.M (or M=lin)")
    if isinstance(M, LinearModel):
        M = M.M
    M = sp.csr_matrix(M, dtype=np.float64) if sp.issparse(M) else sp.csr_matrix(np.asarray(M, dtype=np.float64))
    if M.shape != (n, n):
        raise ReductionError(f"M has shape {M.shape} but the snapshots have n={n} rows")
    return M


def _is_diagonal(M):
    M = M.tocoo()
    return bool(np.all(M.row[M.data != 0] == M.col[M.data != 0]))


# ============================================================================ POD (eq. 17-23)
def _choose_rank(s, total, r, tol, r_max, rank, name, block):
    """The retained rank: fixed r, or the smallest r with captured energy >= 1 - tol."""
    if tol is not None:
        tol = float(tol)
        if not 0.0 < tol < 1.0:
            raise ReductionError(f"tol must lie in (0, 1), got {tol}")
        curve = np.cumsum(s**2) / total
        hits = np.flatnonzero(curve >= 1.0 - tol)
        r = int(hits[0]) + 1 if hits.size else s.size
        r = min(r, rank)
    else:
        r = _check_rank_arg(r, name)
    if r_max is not None:
        r = min(r, _check_rank_arg(r_max, "max_r"))
    if r > rank:
        shown = ", ".join(f"{x:.3g}" for x in s[: min(s.size, rank + 2)])
        raise ReductionError(f"{name}={r} exceeds the numerical rank {rank} of the {block} snapshots "
                             f"(leading singular values {shown}): lower {name} or add snapshots")
    return r


def _pod_block(S, r, tol, r_max, M, name, block, method, n_values):
    """POD basis of one block: (V (n, r), singular values, total energy)."""
    n, s = S.shape
    MS = S if M is None else np.asarray(M @ S)  # the weighted snapshots, for the energy and the Gram matrix
    total = float(np.einsum("ij,ij->", S, MS))
    if total == 0.0:
        raise ReductionError(f"the {block} snapshots are all zero: nothing to build a basis from")
    diag = None
    if M is not None and _is_diagonal(M):
        diag = M.diagonal()
        if np.any(diag <= 0):
            raise ReductionError("the lumped mass matrix has non-positive entries: it is not positive definite")
    if method == "auto":
        small = min(n, s) <= 500 and (M is None or diag is not None or n <= 2000)
        method = "svd" if small else "gram"
    eps = np.finfo(float).eps
    if method == "svd":
        # weighted snapshots L^T S with M = L L^T: their left singular vectors U give V = L^-T U
        if M is None:
            St = S
        elif diag is not None:
            St = S * np.sqrt(diag)[:, None]
        else:
            try:
                L = np.linalg.cholesky(M.toarray())
            except np.linalg.LinAlgError as exc:
                raise ReductionError("the mass matrix is not positive definite (Cholesky failed)") from exc
            St = L.T @ S
        U, sv, _ = np.linalg.svd(St, full_matrices=False)
        rank = int(np.sum(sv > max(n, s) * eps * 10 * sv[0]))
        r = _choose_rank(sv, total, r, tol, r_max, rank, name, block)
        V = U[:, :r]
        if diag is not None:
            V = V / np.sqrt(diag)[:, None]
        elif M is not None:
            V = sla.solve_triangular(L.T, V, lower=False)
    elif method == "gram":
        # method of snapshots: G = S^T M S (s x s), top eigenpairs (lam, y) -> basis S y / sqrt(lam)
        G = S.T @ MS
        G = 0.5 * (G + G.T)
        if n_values is None:
            lam, Y = sla.eigh(G, driver="evd")  # all s eigenpairs (divide and conquer: fast, predictable)
        else:
            k = min(s, max(int(n_values), 1 if tol is not None else _check_rank_arg(r, name)))
            lam, Y = sla.eigh(G, subset_by_index=[s - k, s - 1], driver="evr")
            if tol is not None and k < s and np.sum(lam) < (1.0 - float(tol)) * total:
                lam, Y = sla.eigh(G, driver="evd")  # the requested energy lies beyond the first k values
        lam, Y = lam[::-1], Y[:, ::-1]
        sv = np.sqrt(np.clip(lam, 0.0, None))
        rank = int(np.sum(lam > max(n, s) * eps * 100 * lam[0]))
        r = _choose_rank(sv, total, r, tol, r_max, rank, name, block)
        V = (S @ Y[:, :r]) / sv[:r]
    else:
        raise ReductionError(f"unknown method {method!r}: use 'auto', 'svd' or 'gram'")
    V = _orthonormalize(V, M)
    return _sign_fix(V), sv, total


def _snapshot_matrices(snapshots):
    if isinstance(snapshots, Snapshots):
        return snapshots.velocities, snapshots.displacements
    if isinstance(snapshots, (tuple, list)) and len(snapshots) == 2:
        s = Snapshots(snapshots[0], snapshots[1])
        return s.velocities, s.displacements
    raise ReductionError(f"pod() needs Snapshots or a (velocities, displacements) pair, got "
                         f"{type(snapshots).__name__}")


def pod(snapshots, r_v=3, r_d=3, *, tol=None, max_r=None, inner_product="euclidean", M=None, method="auto",
        n_singular_values=None) -> Projection:
    """Structure-preserving POD: separate bases for velocities and displacements (eq. 22-23).

    Args:
        snapshots: :class:`Snapshots` (or a (velocities, displacements) pair of (n, s) arrays).
        r_v, r_d: retained ranks (ignored when ``tol`` is given).
        tol: captured-energy tolerance: per block, the smallest r with
            sum_{i<=r} s_i^2 / sum_i s_i^2 >= 1 - tol. A scalar or a (tol_v, tol_d) pair.
        max_r: optional cap on the ranks chosen by ``tol`` (scalar or pair).
        inner_product: "euclidean" (Vv^T Vv = I, Wv = Vv) or "mass" (Vv^T M Vv = I,
            Wv = M Vv, so W^T V = I; the singular values are those of the
            M-weighted snapshots L^T S, M = L L^T).
        M: the (n, n) mass matrix [kg] (or a LinearModel), required for "mass".
        method: "svd" (LAPACK thin SVD of the weighted snapshots L^T S, M = L L^T;
            L = sqrt(M) for a lumped M, a dense Cholesky factor otherwise, so n must
            be moderate), "gram" (method of snapshots: top eigenpairs of the s x s
            matrix S^T M S; any sparse SPD M, nothing of size n x n is formed) or
            "auto" (svd when min(n, s) <= 500 and M is the identity, diagonal or
            n <= 2000; else gram, which for n ~ 4600, s ~ 3000 takes about 2 s per
            block against about 15 s for the SVD).
        n_singular_values: with method "gram", compute only this many leading
            eigenpairs of the s x s matrix (default: all, by divide and conquer; all
            are computed anyway when ``tol`` needs more).
            The captured-energy denominator always uses all of them (the squared
            M-weighted Frobenius norm of the snapshots).

    Returns:
        :class:`Projection` with ``singular_values_v`` / ``singular_values_d``.

    Raises:
        ReductionError: empty or all-zero snapshots, mismatched sizes, a rank
            larger than the numerical rank of the snapshots, a bad M.
    """
    Sv, Sd = _snapshot_matrices(snapshots)
    n, s = Sv.shape
    if n == 0 or s == 0:
        raise ReductionError(f"the snapshots are empty (n={n} DOFs, s={s} snapshots)")
    if inner_product not in ("euclidean", "mass"):
        raise ReductionError(f"inner_product must be 'euclidean' or 'mass', got {inner_product!r}")
    Mm = _get_mass(M, n) if inner_product == "mass" else None
    if inner_product == "euclidean" and M is not None:
        warnings.warn("M is ignored with inner_product='euclidean'", stacklevel=2)
    tol_v, tol_d = _pair(tol, "tol")
    cap_v, cap_d = _pair(max_r, "max_r")
    Vv, sv, tv = _pod_block(Sv, r_v, tol_v, cap_v, Mm, "r_v", "velocity", method, n_singular_values)
    Vd, sd, td = _pod_block(Sd, r_d, tol_d, cap_d, Mm, "r_d", "displacement", method, n_singular_values)
    if Mm is None:
        Wv, Wd = Vv, Vd
    else:
        Wv, Wd = np.asarray(Mm @ Vv), np.asarray(Mm @ Vd)
    info = {"num_snapshots": s, "total_energy_v": tv, "total_energy_d": td, "tol": tol}
    return Projection(Vv, Vd, Wv, Wd, inner_product=inner_product, singular_values_v=sv, singular_values_d=sd,
                      method="pod", info=info)


# ============================================================================ modal
def modal(lin: LinearModel, r_v=3, r_d=3, *, dense_below=400) -> Projection:
    """Modal basis: the lowest eigenmodes of K phi = w^2 M phi, M-orthonormal.

    The same modes serve both blocks: Vv = Phi[:, :r_v], Vd = Phi[:, :r_d],
    W = M V (so W^T V = I, inner product "mass"). Uses
    ``scipy.sparse.linalg.eigsh`` in shift-invert mode about sigma = 0 on the
    generalised problem (needs K positive definite on the free DOFs), or a dense
    ``scipy.linalg.eigh`` when n <= ``dense_below`` or nearly all modes are asked
    for. ``info`` holds the eigenvalues w^2 [rad^2/s^2] and frequencies [Hz].
    K and M are symmetrised ((K + K^T) / 2) first.

    With r_v = r_d = n the projection is a change of coordinates and the reduced
    model reproduces the full one exactly.
    """
    if not isinstance(lin, LinearModel):
        raise ReductionError(f"modal() needs a LinearModel, got {type(lin).__name__}")
    r_v = _check_rank_arg(r_v, "r_v")
    r_d = _check_rank_arg(r_d, "r_d")
    n = lin.n
    k = max(r_v, r_d)
    if k > n:
        raise ReductionError(f"asked for {k} modes but the model has only n={n} free DOFs")
    K = (0.5 * (lin.K + lin.K.T)).tocsc()
    M = (0.5 * (lin.M + lin.M.T)).tocsc()
    if n <= dense_below or k >= n - 1:
        try:
            lam, Phi = sla.eigh(K.toarray(), M.toarray(), subset_by_index=[0, k - 1])
        except np.linalg.LinAlgError as exc:
            raise ReductionError(f"the eigenproblem (K, M) failed ({exc}): M must be positive definite") from exc
    else:
        try:
            lam, Phi = spla.eigsh(K, k=k, M=M, sigma=0.0, which="LM")
        except (RuntimeError, spla.ArpackError, spla.ArpackNoConvergence) as exc:
            raise ReductionError(f"shift-invert eigsh about 0 failed ({exc}): K must be positive definite "
                                 "(fix some nodes) and M positive definite") from exc
    order = np.argsort(lam)
    lam, Phi = lam[order], Phi[:, order]
    scale = max(spla.norm(K, np.inf) / max(spla.norm(M, np.inf), 1e-300), 1e-300)
    if lam[0] <= 1e-12 * scale:
        raise ReductionError(f"K is not positive definite on the free DOFs (lowest eigenvalue w^2 = {lam[0]:.3e}): "
                             "the model has rigid-body or unstable modes; fix some nodes or check the equilibrium")
    Phi = Phi / np.sqrt(np.einsum("ij,ij->j", Phi, M @ Phi))[None, :]
    if np.abs(Phi.T @ (M @ Phi) - np.eye(k)).max() > 1e-10:  # repeated eigenvalues
        Phi = _orthonormalize(Phi, M)
    Phi = _sign_fix(Phi)
    MPhi = np.asarray(M @ Phi)
    info = {"eigenvalues": lam, "omega": np.sqrt(lam), "frequencies_hz": np.sqrt(lam) / (2 * np.pi)}
    return Projection(Phi[:, :r_v], Phi[:, :r_d], MPhi[:, :r_v], MPhi[:, :r_d], inner_product="mass",
                      method="modal", info=info)


# ============================================================================ SOBT
def _psd_factor(X, rtol=1e-13):
    """L with L L^T = X for a symmetric positive semi-definite X (eigen-decomposition, tiny modes dropped)."""
    X = 0.5 * (X + X.T)
    lam, U = np.linalg.eigh(X)
    keep = lam > rtol * max(lam.max(), 0.0)
    if not np.any(keep):
        raise ReductionError("a Gramian is zero: the system is not controllable / observable from the chosen "
                             "inputs / outputs")
    return U[:, keep] * np.sqrt(lam[keep])[None, :]


def _balanced_pair(Rc, Lo, r, name):
    """Balanced trial / test bases of one block from Gramian factors (square-root method,
    balancing-free: orthonormalised then biorthogonalised W <- W (V^T W)^-1)."""
    U, s, VT = np.linalg.svd(Lo.T @ Rc, full_matrices=False)
    rank = int(np.sum(s > s[0] * 1e-12))
    if r > rank:
        raise ReductionError(f"r={r} exceeds the {rank} non-negligible {name} singular values "
                             f"({', '.join(f'{x:.3g}' for x in s[:rank + 1])})")
    V, _ = np.linalg.qr(Rc @ VT[:r].T)
    W, _ = np.linalg.qr(Lo @ U[:, :r])
    G = V.T @ W
    if np.linalg.cond(G) > 1e12:
        raise ReductionError(f"the {name} balanced bases are (nearly) orthogonal to each other: lower r")
    return V, W @ np.linalg.inv(G), s


def _sobt_dense(lin, r, variant):
    n = lin.n
    A, B, C = lin.state_space(dense=True)
    if np.linalg.eigvals(A).real.max() >= 0:
        raise ReductionError("the linear model is not asymptotically stable: balanced truncation needs "
                             "a damped model (D positive definite) with K positive definite")
    try:
        P = sla.solve_continuous_lyapunov(A, -B @ B.T)
        Q = sla.solve_continuous_lyapunov(A.T, -C.T @ C)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ReductionError(f"the Lyapunov equations could not be solved ({exc}): is the model stable "
                             "(D positive definite, K positive definite)?") from exc
    # position (d) and velocity (v) blocks of the Gramians of eq. (9); for the standard form
    # these equal the E-form Gramians of pyMOR up to M (vo_std = M vo_E M)
    Rp, Lp = _psd_factor(P[n:, n:]), _psd_factor(Q[n:, n:])
    V1, W1, sp_ = _balanced_pair(Rp, Lp, r, "position")
    if variant == "fv":
        V = _orthonormalize(V1, lin.M)
        W = np.asarray(lin.M @ V)
        return V, V, W, W, sp_, sp_
    Rv, Lv = _psd_factor(P[:n, :n]), _psd_factor(Q[:n, :n])
    V2, W2, sv_ = _balanced_pair(Rv, Lv, r, "velocity")
    return V2, V1, W2, W1, sv_, sp_


def _pymor_va(va):
    a = np.asarray(va.to_numpy())
    if a.shape == (va.dim, len(va)):
        return a
    return a.T


def _sobt_pymor(lin, r, variant):
    try:
        from pymor.models.iosys import SecondOrderModel
        from pymor.reductors.sobt import SOBTfvReductor, SOBTReductor
    except ImportError as exc:
        raise ImportError("sobt(backend='pymor') needs pyMOR, which is not installed: pip install pymor "
                          "(or use backend='dense' for small models)") from exc
    n = lin.n
    C = lin.C.tocsr()
    fom = SecondOrderModel.from_matrices(lin.M.tocsc(), lin.D.tocsc(), lin.K.tocsc(), lin.H.T.toarray(),
                                         C[:, n:].toarray(), Cv=C[:, :n].toarray())
    if variant == "fv":
        red = SOBTfvReductor(fom)
        red.reduce(r)
        V = _orthonormalize(_pymor_va(red.V), lin.M)
        W = np.asarray(lin.M @ V)
        s = np.asarray(fom.psv())
        return V, V, W, W, s, s
    red = SOBTReductor(fom)
    red.reduce(r)
    V1, W1 = _pymor_va(red.V1), _pymor_va(red.W1)  # positions
    V2, W2 = _pymor_va(red.V2), _pymor_va(red.W2)  # velocities (W2 in pyMOR's E-form: multiply by M)
    Wd = W1 @ np.linalg.inv(V1.T @ W1)
    MW2 = np.asarray(lin.M @ W2)
    Wv = MW2 @ np.linalg.inv(V2.T @ MW2)
    return V2, V1, Wv, Wd, np.asarray(fom.vsv()), np.asarray(fom.psv())


def sobt(lin: LinearModel, r, *, variant="sobt", backend="auto", max_dense_n=600) -> Projection:
    """Second-order balanced truncation (the paper's ref. [17] family), structure-preserving.

    ``variant="sobt"`` (default): Chahlaoui, Lemonnier, Vandendorpe & Van Dooren
    (2006), as pyMOR's ``SOBTReductor``: the position Gramians (the d blocks of
    the controllability and observability Gramians of eq. 9) are balanced for the
    displacement basis (Vd, Wd), the velocity Gramians for the velocity basis
    (Vv, Wv), each truncated to r. The reduced model keeps the block structure of
    eq. (22-23): A_r = [[-Wv^T M^-1 D Vv, -Wv^T M^-1 K Vd], [Wd^T Vv, 0]], which is
    the pyMOR reduced second-order model up to a change of coordinates.
    ``variant="fv"``: free-velocity balancing (Meyer & Srinivasan 1996): one
    position-balanced basis V for both blocks, made M-orthonormal, Galerkin in the
    M inner product (W = M V), which keeps the reduced M (= I), D, K symmetric
    positive definite and hence the reduced model stable.

    ``backend``: "dense" (our implementation: dense Gramians from
    ``scipy.linalg.solve_continuous_lyapunov`` (Bartels-Stewart) on the 2n x 2n
    standard form of eq. 9; O((2n)^3): about 1 s for n = 300, minutes for
    n = 1000 on one core; n <= ``max_dense_n``), "pymor" (pyMOR's low-rank ADI
    Gramians on the sparse matrices; needs ``pip install pymor`` and few outputs;
    ADI can converge slowly for lightly damped models) or "auto" (dense when
    n <= max_dense_n, else pyMOR). Needs an asymptotically stable
    model (D and K positive definite) with an input-output map (H, C) that is
    not zero. Bases are computed by the balancing-free square-root method, so W^T V = I.

    Returns a :class:`Projection` (r_v = r_d = r, inner product "oblique";
    singular_values_v / _d are the velocity / position singular values).
    """
    if not isinstance(lin, LinearModel):
        raise ReductionError(f"sobt() needs a LinearModel, got {type(lin).__name__}")
    r = _check_rank_arg(r, "r")
    if variant not in ("sobt", "fv"):
        raise ReductionError(f"variant must be 'sobt' or 'fv', got {variant!r}")
    if r >= lin.n:
        raise ReductionError(f"r={r} must be smaller than n={lin.n}")
    if lin.m == 0 or lin.p == 0:
        raise ReductionError("balanced truncation needs at least one input (row of H) and one output (row of C)")
    if backend == "auto":
        backend = "dense" if lin.n <= max_dense_n else "pymor"
    if backend == "dense":
        if lin.n > max_dense_n:
            raise ReductionError(f"dense SOBT with n={lin.n} > max_dense_n={max_dense_n} costs O((2n)^3): use "
                                 "backend='pymor' (pip install pymor) or raise max_dense_n")
        Vv, Vd, Wv, Wd, sv, sd = _sobt_dense(lin, r, variant)
    elif backend == "pymor":
        Vv, Vd, Wv, Wd, sv, sd = _sobt_pymor(lin, r, variant)
    else:
        raise ReductionError(f"backend must be 'auto', 'dense' or 'pymor', got {backend!r}")
    return Projection(Vv, Vd, Wv, Wd, inner_product="oblique" if variant == "sobt" else "mass",
                      singular_values_v=sv, singular_values_d=sd, method="sobt",
                      info={"variant": variant, "backend": backend})
