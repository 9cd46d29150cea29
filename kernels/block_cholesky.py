"""Warp kernels of a sparse Cholesky factorisation of the step matrix in 3x3 node blocks, and of
the CG that it preconditions (warpsoft.solvers.factorizations.BlockCholesky).

The step matrix A (N x N blocks of 3x3, SPD) is factored as P A P^T = L L^T, P a node ordering
fixed once with the pattern of L (the symbolic analysis, on the host). L is stored by block
columns: the strictly lower blocks of column j at positions colptr[j] .. colptr[j + 1] (rows
rowind, ascending) and the inverse of its diagonal block in dinv[j]. The numeric factorisation
is left-looking, one block column at a time:

    W_i = A_ij - sum_{k < j} L_ik L_jk^T  (rows i >= j of column j, W_j the diagonal),
    L_jj = chol(W_j),  L_ij = W_i L_jj^{-T},

the columns k with L_jk != 0 listed by the row structure (rowptr, row_col, row_pos: row j's
blocks as (column k, position in column k)). Every loop is over 3x3 blocks, so an index is read
per 27 multiply-adds. These kernels run one thread (`dim=1`): the host's sequential work, compiled.

The preconditioned CG (`block_pcg`) runs a whole solve in one launch: the BSR product, the
preconditioner z = Q L^{-T} L^{-1} Q^T r with Q = blockdiag(R_i Rs_i^T) (the nodal rotations now
and at the factored step; identity where not rotated) and the vector updates, to ||r|| <= tol ||b||.
"""

import functools

import warp as wp

from warpsoft.kernels import kernel

#: the factorisation's and solves' module options: -O3 (Warp's CPU default is -O2)
OPTIONS = {"optimization_level": 3}


@functools.lru_cache(maxsize=None)
def block_cholesky_kernels():
    """The kernels (float64)."""
    scalar = wp.float64
    vec3 = wp.types.vector(3, scalar)
    mat33 = wp.types.matrix((3, 3), scalar)

    @wp.func
    def chol3_inverse(D: mat33, info: wp.array(dtype=wp.int32), j: int):
        """L^{-1} for D = L L^T (3x3, lower L); info[0] = j + 1 where D is not positive definite."""
        zero = scalar(0.0)
        a = D[0, 0]
        if a <= zero:
            info[0] = j + 1
            return wp.identity(3, scalar)
        l00 = wp.sqrt(a)
        l10 = D[1, 0] / l00
        l20 = D[2, 0] / l00
        b = D[1, 1] - l10 * l10
        if b <= zero:
            info[0] = j + 1
            return wp.identity(3, scalar)
        l11 = wp.sqrt(b)
        l21 = (D[2, 1] - l20 * l10) / l11
        c = D[2, 2] - l20 * l20 - l21 * l21
        if c <= zero:
            info[0] = j + 1
            return wp.identity(3, scalar)
        l22 = wp.sqrt(c)
        # inverse of the lower triangle
        i00 = scalar(1.0) / l00
        i11 = scalar(1.0) / l11
        i22 = scalar(1.0) / l22
        i10 = -l10 * i00 * i11
        i21 = -l21 * i11 * i22
        i20 = -(l20 * i00 + l21 * i10) * i22
        return mat33(i00, zero, zero, i10, i11, zero, i20, i21, i22)

    @kernel(module_options=OPTIONS)
    def factor(A: wp.array(dtype=mat33), num_cols: int, colptr: wp.array(dtype=wp.int32),
               rowind: wp.array(dtype=wp.int32), source: wp.array(dtype=wp.int32),
               diag_source: wp.array(dtype=wp.int32), rowptr: wp.array(dtype=wp.int32),
               row_col: wp.array(dtype=wp.int32), row_pos: wp.array(dtype=wp.int32),
               W: wp.array(dtype=mat33), L: wp.array(dtype=mat33), dinv: wp.array(dtype=mat33),
               info: wp.array(dtype=wp.int32)):
        """The numeric factorisation (one thread): A the step matrix's BSR blocks, source[p] the
        BSR block of L's position p (-1: fill), diag_source[j] that of column j's diagonal."""
        info[0] = 0
        for j in range(num_cols):
            for p in range(colptr[j], colptr[j + 1]):
                s = source[p]
                if s >= 0:
                    W[rowind[p]] = A[s]
                else:
                    W[rowind[p]] = mat33()
            D = A[diag_source[j]]
            for q in range(rowptr[j], rowptr[j + 1]):
                k = row_col[q]
                p = row_pos[q]
                LjkT = wp.transpose(L[p])
                D = D - L[p] * LjkT
                for p2 in range(p + 1, colptr[k + 1]):
                    i = rowind[p2]
                    W[i] = W[i] - L[p2] * LjkT
            Linv = chol3_inverse(D, info, j)
            dinv[j] = Linv
            LinvT = wp.transpose(Linv)
            for p in range(colptr[j], colptr[j + 1]):
                L[p] = W[rowind[p]] * LinvT

    @wp.func
    def apply_inverse(r: wp.array(dtype=vec3), z: wp.array(dtype=vec3), y: wp.array(dtype=vec3), num_cols: int,
                      perm: wp.array(dtype=wp.int32), colptr: wp.array(dtype=wp.int32),
                      rowind: wp.array(dtype=wp.int32), L: wp.array(dtype=mat33), dinv: wp.array(dtype=mat33),
                      R: wp.array(dtype=mat33), Rs: wp.array(dtype=mat33), rotate: int):
        """z = Q A_s^{-1} Q^T r, Q_i = R_i Rs_i^T (y: workspace in the factor's order)."""
        for j in range(num_cols):
            i = perm[j]
            v = r[i]
            if rotate != 0:
                v = Rs[i] * (wp.transpose(R[i]) * v)
            y[j] = v
        for j in range(num_cols):
            yj = dinv[j] * y[j]
            y[j] = yj
            for p in range(colptr[j], colptr[j + 1]):
                i = rowind[p]
                y[i] = y[i] - L[p] * yj
        for jj in range(num_cols):
            j = num_cols - 1 - jj
            s = y[j]
            for p in range(colptr[j], colptr[j + 1]):
                s = s - wp.transpose(L[p]) * y[rowind[p]]
            y[j] = wp.transpose(dinv[j]) * s
        for j in range(num_cols):
            i = perm[j]
            v = y[j]
            if rotate != 0:
                v = R[i] * (wp.transpose(Rs[i]) * v)
            z[i] = v

    @kernel(module_options=OPTIONS)
    def solve(b: wp.array(dtype=vec3), x: wp.array(dtype=vec3), y: wp.array(dtype=vec3), num_cols: int,
              perm: wp.array(dtype=wp.int32), colptr: wp.array(dtype=wp.int32), rowind: wp.array(dtype=wp.int32),
              L: wp.array(dtype=mat33), dinv: wp.array(dtype=mat33), R: wp.array(dtype=mat33),
              Rs: wp.array(dtype=mat33), rotate: int):
        """x = Q A_s^{-1} Q^T b (one thread)."""
        apply_inverse(b, x, y, num_cols, perm, colptr, rowind, L, dinv, R, Rs, rotate)

    @kernel(module_options=OPTIONS)
    def solve_columns(B: wp.array2d(dtype=vec3), X: wp.array2d(dtype=vec3), Y: wp.array2d(dtype=vec3), num_cols: int,
                      perm: wp.array(dtype=wp.int32), colptr: wp.array(dtype=wp.int32),
                      rowind: wp.array(dtype=wp.int32), L: wp.array(dtype=mat33), dinv: wp.array(dtype=mat33)):
        """X[c] = A^{-1} B[c] for each right-hand side c (one thread each; Y: their workspaces)."""
        c = wp.tid()
        for j in range(num_cols):
            Y[c, j] = B[c, perm[j]]
        for j in range(num_cols):
            yj = dinv[j] * Y[c, j]
            Y[c, j] = yj
            for p in range(colptr[j], colptr[j + 1]):
                i = rowind[p]
                Y[c, i] = Y[c, i] - L[p] * yj
        for jj in range(num_cols):
            j = num_cols - 1 - jj
            s = Y[c, j]
            for p in range(colptr[j], colptr[j + 1]):
                s = s - wp.transpose(L[p]) * Y[c, rowind[p]]
            Y[c, j] = wp.transpose(dinv[j]) * s
        for j in range(num_cols):
            X[c, perm[j]] = Y[c, j]

    @wp.func
    def dot_all(a: wp.array(dtype=vec3), b: wp.array(dtype=vec3), n: int):
        s = scalar(0.0)
        for i in range(n):
            s = s + wp.dot(a[i], b[i])
        return s

    @kernel(module_options=OPTIONS)
    def pcg(A: wp.array(dtype=mat33), offsets: wp.array(dtype=wp.int32), columns: wp.array(dtype=wp.int32),
            b: wp.array(dtype=vec3), x: wp.array(dtype=vec3), r: wp.array(dtype=vec3), z: wp.array(dtype=vec3),
            p: wp.array(dtype=vec3), Ap: wp.array(dtype=vec3), y: wp.array(dtype=vec3), num_cols: int,
            perm: wp.array(dtype=wp.int32), colptr: wp.array(dtype=wp.int32), rowind: wp.array(dtype=wp.int32),
            L: wp.array(dtype=mat33), dinv: wp.array(dtype=mat33), R: wp.array(dtype=mat33),
            Rs: wp.array(dtype=mat33), rotate: int, tol: scalar, max_iterations: int,
            result: wp.array(dtype=wp.int32)):
        """CG from x = 0 preconditioned by the rotated factor, to ||r|| <= tol ||b|| (one thread):
        result = (iterations, converged)."""
        n = num_cols
        for i in range(n):
            x[i] = vec3()
            r[i] = b[i]
        limit = tol * tol * dot_all(b, b, n)
        result[0] = 0
        result[1] = 1
        if limit > scalar(0.0):
            result[1] = 0
            apply_inverse(r, z, y, n, perm, colptr, rowind, L, dinv, R, Rs, rotate)
            for i in range(n):
                p[i] = z[i]
            rz = dot_all(r, z, n)
            k = int(0)
            while k < max_iterations:
                k += 1
                pAp = scalar(0.0)
                for i in range(n):
                    s = vec3()
                    for q in range(offsets[i], offsets[i + 1]):
                        s = s + A[q] * p[columns[q]]
                    Ap[i] = s
                    pAp = pAp + wp.dot(p[i], s)
                alpha = rz / pAp
                rr = scalar(0.0)
                for i in range(n):
                    x[i] = x[i] + alpha * p[i]
                    ri = r[i] - alpha * Ap[i]
                    r[i] = ri
                    rr = rr + wp.dot(ri, ri)
                if rr <= limit:
                    result[1] = 1
                    break
                apply_inverse(r, z, y, n, perm, colptr, rowind, L, dinv, R, Rs, rotate)
                rz_new = dot_all(r, z, n)
                beta = rz_new / rz
                rz = rz_new
                for i in range(n):
                    p[i] = z[i] + beta * p[i]
            result[0] = k

    return dict(vec3=vec3, mat33=mat33, factor=factor, solve=solve, solve_columns=solve_columns, pcg=pcg)


@functools.lru_cache(maxsize=None)
def polar_newton_kernel(scalar):
    """R_i = the polar factor of acc_i by `iterations` Newton steps X <- (X + X^{-T}) / 2 from
    X = acc_i / ||acc_i|| (quadratic convergence for any nonsingular start; no SVD): one thread
    per node, scalar type `scalar`. A node whose sum is (nearly) singular gets the identity: a
    preconditioner's rotations need not be exact."""
    mat33 = wp.types.matrix((3, 3), scalar)

    @kernel()
    def polar_newton(acc: wp.array(dtype=mat33), iterations: int, R: wp.array(dtype=mat33)):
        i = wp.tid()
        X = acc[i]
        nrm = wp.sqrt(wp.ddot(X, X) / scalar(3.0))
        if nrm <= scalar(0.0):
            R[i] = wp.identity(3, scalar)
            return
        X = X / nrm
        if wp.determinant(X) <= scalar(1.0e-6):
            R[i] = wp.identity(3, scalar)
            return
        for it in range(iterations):
            X = scalar(0.5) * (X + wp.transpose(wp.inverse(X)))
        R[i] = X

    return polar_newton
