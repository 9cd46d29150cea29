"""Warp kernels of corotated linear tetrahedral FEM (one thread per tetrahedron).

Notation (per tetrahedron, nodes 0..3, rest positions X_i, current x_i):
    Dm = [X1-X0, X2-X0, X3-X0],  Bm = Dm^{-1},  g_j = row (j-1) of Bm (j = 1..3),
    g_0 = -(g_1 + g_2 + g_3),  F = sum_j x_j g_j^T  (deformation gradient),
    F = R S (polar decomposition, R a proper rotation, S symmetric).
Energy (corotated linear elasticity, small strains in the rotated frame):
    Psi = V (mu ||S - I||_F^2 + lambda/2 tr(S - I)^2)               [J]
First Piola stress and nodal elastic forces:
    P = 2 mu (F - R) + lambda tr(S - I) R,   f_j = -V P g_j          [N]
which equals -R K_e (R^T x - X) with K_e the linear element stiffness (the
force of SOFA's corotated tetrahedra, paper eq. 1). Two stiffness operators:
    K_co  = R K_e R^T         the SPD corotated stiffness the time step uses;
    K_tan = -df/dx            the exact tangent, rotation terms included,
            dP = 2 mu dF + (lambda tr(S-I) - 2 mu) dR + lambda (R:dF) R,
            dR = R [w]_x,  (tr(S) I - S) w = axial(R^T dF - dF^T R).
Kernels are built per scalar type (float32 or float64) by `fem_kernels`.
"""

import functools

import warp as wp

from warpsoft.kernels import kernel


@functools.lru_cache(maxsize=None)
def fem_kernels(scalar):
    """The FEM kernels and functions for one Warp scalar type (wp.float32 or wp.float64)."""
    vec3 = wp.types.vector(3, scalar)
    mat33 = wp.types.matrix((3, 3), scalar)
    eye_tol = scalar(1.0e-30)
    # squared step of the Newton polar start at which it has converged (its next step is at round-off)
    newton_tol = scalar(1.0e-18) if scalar == wp.float64 else scalar(1.0e-10)

    @wp.func
    def axial(A: mat33):
        # axial vector of the skew part times two: A - A^T = [a]_x
        return vec3(A[2, 1] - A[1, 2], A[0, 2] - A[2, 0], A[1, 0] - A[0, 1])

    @wp.func
    def rodrigues(w: vec3):
        th = wp.length(w)
        one = scalar(1.0)
        K = mat33(scalar(0.0), -w[2], w[1], w[2], scalar(0.0), -w[0], -w[1], w[0], scalar(0.0))
        a = one
        b = scalar(0.5)
        if th > scalar(1.0e-8):
            a = wp.sin(th) / th
            b = (one - wp.cos(th)) / (th * th)
        return wp.identity(3, scalar) + a * K + b * (K * K)

    @wp.func
    def svd_polar_start(F: mat33):
        """The rotation of F's SVD, signs fixed so that det R = +1, the smallest singular value
        taking the sign of det F (robust for inverted elements)."""
        U = mat33()
        sig = vec3()
        V = mat33()
        wp.svd3(F, U, sig, V)
        # flip the column of the smallest singular value where a factor is a reflection
        flip = vec3(scalar(1.0), scalar(1.0), scalar(-1.0))
        if wp.abs(sig[0]) <= wp.abs(sig[1]) and wp.abs(sig[0]) <= wp.abs(sig[2]):
            flip = vec3(scalar(-1.0), scalar(1.0), scalar(1.0))
        elif wp.abs(sig[1]) <= wp.abs(sig[2]):
            flip = vec3(scalar(1.0), scalar(-1.0), scalar(1.0))
        if wp.determinant(U) < scalar(0.0):
            U = U * wp.diag(flip)
        if wp.determinant(V) < scalar(0.0):
            V = V * wp.diag(flip)
        return U * wp.transpose(V)

    @wp.func
    def newton_polar_start(F: mat33, scale: scalar):
        """The polar factor of a well-conditioned F (det F > 0) by scaled Newton steps
        X <- (g X + X^{-T} / g) / 2, g = det(X)^(-1/3) (Higham), several times cheaper than an
        SVD; a matrix with R[0, 0] = 3 where F is not so (det F small or negative, or no
        convergence in 8 steps): the caller takes the SVD's start then."""
        fail = mat33(scalar(3.0), scalar(0.0), scalar(0.0), scalar(0.0), scalar(0.0), scalar(0.0),
                     scalar(0.0), scalar(0.0), scalar(0.0))
        d = wp.determinant(F)
        # det F against the cube of F's rms singular value: well inside the non-inverted elements
        s3 = scale / scalar(3.0)
        if d <= scalar(0.05) * s3 * wp.sqrt(s3):
            return fail
        X = F
        for it in range(8):
            g = wp.pow(wp.determinant(X), scalar(-1.0) / scalar(3.0))
            Y = scalar(0.5) * (g * X + wp.transpose(wp.inverse(X)) / g)
            D = Y - X
            X = Y
            if wp.ddot(D, D) <= newton_tol:
                return X
        return fail

    @wp.func
    def polar_rotation(F: mat33, iterations: int):
        """Rotation R of F = R S, refined by Newton steps on skew(R^T F) = 0.

        Starts from scaled Newton steps where F is well-conditioned (det F > 0), else
        from Warp's fixed-sweep SVD (signs fixed so that det R = +1, the smallest
        singular value taking the sign of det F: robust for inverted elements), and
        refines to round-off: each step solves
        (tr(S) I - S) w = axial(S - S^T) for S = sym(R^T F) and sets R <- R exp([w]_x).
        """
        scale = wp.ddot(F, F) + eye_tol
        R = newton_polar_start(F, scale)
        if R[0, 0] > scalar(2.0):  # no start that way: the SVD's
            R = svd_polar_start(F)
        for it in range(iterations):
            A = wp.transpose(R) * F
            a = axial(A)
            if wp.dot(a, a) <= scalar(1.0e-32) * scale:
                break
            S = scalar(0.5) * (A + wp.transpose(A))
            J = wp.trace(S) * wp.identity(3, scalar) - S
            dJ = wp.determinant(J)
            if wp.abs(dJ) > scalar(1.0e-12) * scale * wp.sqrt(scale):
                w = wp.inverse(J) * a
                R = R * rodrigues(w)
        return R

    @wp.func
    def deformation_gradient(x: wp.array(dtype=vec3), tets: wp.array2d(dtype=wp.int32), e: int, Bm: mat33):
        i0 = tets[e, 0]
        x0 = x[i0]
        Ds = mat33()
        for k in range(3):
            d = x[tets[e, k + 1]] - x0
            for a in range(3):
                Ds[a, k] = d[a]
        return Ds * Bm

    @wp.func
    def shape_gradient(Bm: mat33, j: int):
        if j == 0:
            return -vec3(Bm[0, 0] + Bm[1, 0] + Bm[2, 0], Bm[0, 1] + Bm[1, 1] + Bm[2, 1], Bm[0, 2] + Bm[1, 2] + Bm[2, 2])
        return vec3(Bm[j - 1, 0], Bm[j - 1, 1], Bm[j - 1, 2])

    @wp.func
    def rest_block(B: mat33, V: scalar, m: scalar, l: scalar, j: int, k: int):
        # K0_jk of a tet: the linear isotropic stiffness between its local nodes j and k
        gj = shape_gradient(B, j)
        gk = shape_gradient(B, k)
        return V * (m * wp.dot(gj, gk) * wp.identity(3, scalar) + m * wp.outer(gk, gj) + l * wp.outer(gj, gk))

    @wp.func
    def touches_fixed(r: int, c: int, fixed: wp.array(dtype=wp.int32)):
        # whether block (r, c) lies in the row or column of a fixed node
        return fixed[r] != 0 or fixed[c] != 0

    @wp.func
    def fixed_block(r: int, c: int):
        # such a block of the step matrix: identity on the diagonal, zero elsewhere (dv = 0 there)
        if r == c:
            return wp.identity(3, scalar)
        return mat33()

    @kernel()
    def corotated_forces(
        x: wp.array(dtype=vec3),
        w: wp.array(dtype=vec3),
        tets: wp.array2d(dtype=wp.int32),
        Bm: wp.array(dtype=mat33),
        vol: wp.array(dtype=scalar),
        mu: wp.array(dtype=scalar),
        lam: wp.array(dtype=scalar),
        polar_iterations: int,
        scale_b: scalar,
        scale_1: scalar,
        beta: wp.array(dtype=scalar),
        block_index: wp.array2d(dtype=wp.int32),
        write_blocks: int,
        f: wp.array(dtype=vec3),
        Kw: wp.array(dtype=vec3),
        rot: wp.array(dtype=mat33),
        energy: wp.array(dtype=scalar),
        blocks: wp.array(dtype=mat33),
    ):
        """Elastic forces f += -V P g_j, Kw += K_co w, and (if write_blocks) (scale_b beta_e + scale_1) K_co
        into blocks, beta_e = beta[e] the element's Rayleigh stiffness coefficient [s] (the step passes
        scale_b = h, scale_1 = h^2: h b_e + h^2; scale_b = 0, scale_1 = 1 gives K_co itself)."""
        e = wp.tid()
        B = Bm[e]
        F = deformation_gradient(x, tets, e, B)
        R = polar_rotation(F, polar_iterations)
        rot[e] = R
        S = wp.transpose(R) * F
        S = scalar(0.5) * (S + wp.transpose(S))
        E = S - wp.identity(3, scalar)
        tr = wp.trace(E)
        V = vol[e]
        m = mu[e]
        l = lam[e]
        energy[e] = V * (m * wp.ddot(E, E) + scalar(0.5) * l * tr * tr)
        P = scalar(2.0) * m * (F - R) + l * tr * R
        # rotated-frame displacement gradient of w: sum_k (R^T w_k) g_k^T
        Gw = mat33()
        for k in range(4):
            Gw = Gw + wp.outer(wp.transpose(R) * w[tets[e, k]], shape_gradient(B, k))
        # linear stress of that gradient: mu (G + G^T) + lambda tr(G) I
        Pw = m * (Gw + wp.transpose(Gw)) + l * wp.trace(Gw) * wp.identity(3, scalar)
        for j in range(4):
            gj = shape_gradient(B, j)
            nj = tets[e, j]
            wp.atomic_sub(f, nj, V * (P * gj))
            wp.atomic_add(Kw, nj, V * (R * (Pw * gj)))
        if write_blocks != 0:
            k_scale = scale_b * beta[e] + scale_1
            # K0_kj = K0_jk^T: each pair's rotated block once, its transpose for the other side
            for j in range(4):
                for k in range(j, 4):
                    K0 = rest_block(B, V, m, l, j, k)
                    blk = k_scale * (R * K0 * wp.transpose(R))
                    wp.atomic_add(blocks, block_index[e, j * 4 + k], blk)
                    if k != j:
                        wp.atomic_add(blocks, block_index[e, k * 4 + j], wp.transpose(blk))

    @kernel()
    def gather_blocks(
        mass_blocks: wp.array(dtype=mat33),
        h: scalar,
        alpha: wp.array(dtype=scalar),
        beta: wp.array(dtype=scalar),
        contrib_offsets: wp.array(dtype=wp.int32),
        contrib: wp.array(dtype=wp.int32),
        Bm: wp.array(dtype=mat33),
        vol: wp.array(dtype=scalar),
        mu: wp.array(dtype=scalar),
        lam: wp.array(dtype=scalar),
        rot: wp.array(dtype=mat33),
        block_row: wp.array(dtype=wp.int32),
        block_col: wp.array(dtype=wp.int32),
        fixed: wp.array(dtype=wp.int32),
        blocks: wp.array(dtype=mat33),
    ):
        """One thread per nonzero block b = (i, j) of the step matrix, no atomics:
        blocks[b] = (1 + h a_i) M_b + sum (h b_e + h^2) R_e K0_e,jk R_e^T over the (tet e, local
        pair jk) that touch it (contrib[t] = 16 e + 4 j + k for t in contrib_offsets[b] .. [b + 1],
        the element rotations R_e of the force kernel), a_i = alpha[i] the Rayleigh mass
        coefficient of node i [1/s], b_e = beta[e] the stiffness one of tet e [s]; then
        project_fixed_blocks' rule. The same matrix as mass_step_blocks +
        corotated_forces(write_blocks=1) + project_fixed_blocks."""
        b = wp.tid()
        r = block_row[b]
        col = block_col[b]
        acc = (scalar(1.0) + h * alpha[r]) * mass_blocks[b]
        for t in range(contrib_offsets[b], contrib_offsets[b + 1]):
            c = contrib[t]
            e = c // 16
            jk = c - 16 * e
            j = jk // 4
            R = rot[e]
            k_scale = h * beta[e] + h * h
            acc = acc + k_scale * (R * rest_block(Bm[e], vol[e], mu[e], lam[e], j, jk - 4 * j) * wp.transpose(R))
        if touches_fixed(r, col, fixed):
            acc = fixed_block(r, col)
        blocks[b] = acc

    @kernel()
    def tangent_blocks(
        x: wp.array(dtype=vec3),
        tets: wp.array2d(dtype=wp.int32),
        Bm: wp.array(dtype=mat33),
        vol: wp.array(dtype=scalar),
        mu: wp.array(dtype=scalar),
        lam: wp.array(dtype=scalar),
        polar_iterations: int,
        block_index: wp.array2d(dtype=wp.int32),
        blocks: wp.array(dtype=mat33),
    ):
        """Exact tangent K_tan = -df/dx of the corotated forces into 3x3 blocks."""
        e = wp.tid()
        B = Bm[e]
        F = deformation_gradient(x, tets, e, B)
        R = polar_rotation(F, polar_iterations)
        S = wp.transpose(R) * F
        S = scalar(0.5) * (S + wp.transpose(S))
        tr = wp.trace(S) - scalar(3.0)
        J = wp.trace(S) * wp.identity(3, scalar) - S
        Jinv = mat33()
        if wp.abs(wp.determinant(J)) > scalar(1.0e-14) * wp.ddot(S, S) * wp.sqrt(wp.ddot(S, S)):
            Jinv = wp.inverse(J)
        V = vol[e]
        m = mu[e]
        l = lam[e]
        # dP[b][d] = derivative of P with respect to F[b, d]
        for k in range(4):
            gk = shape_gradient(B, k)
            for b in range(3):
                # dF = e_b gk^T (unit motion of node k along axis b)
                dF = mat33()
                for d in range(3):
                    dF[b, d] = gk[d]
                A = wp.transpose(R) * dF
                wv = Jinv * axial(A)
                W = mat33(scalar(0.0), -wv[2], wv[1], wv[2], scalar(0.0), -wv[0], -wv[1], wv[0], scalar(0.0))
                dR = R * W
                dP = scalar(2.0) * m * dF + (l * tr - scalar(2.0) * m) * dR + l * wp.ddot(R, dF) * R
                for j in range(4):
                    gj = shape_gradient(B, j)
                    col = V * (dP * gj)  # d f_j / d x_{k,b} = -col
                    blk = mat33()
                    for a in range(3):
                        blk[a, b] = col[a]
                    wp.atomic_add(blocks, block_index[e, j * 4 + k], blk)

    @kernel()
    def mass_step_blocks(
        mass_blocks: wp.array(dtype=mat33),
        block_row: wp.array(dtype=wp.int32),
        h: scalar,
        alpha: wp.array(dtype=scalar),
        blocks: wp.array(dtype=mat33),
    ):
        """blocks[b] = (1 + h a_i) M_b, i the block's row and a_i = alpha[i] its node's Rayleigh
        mass coefficient [1/s] (one thread per nonzero block; a block's row and column nodes belong
        to one robot of a batch, so this is (M + h diag(a) M)_b)."""
        b = wp.tid()
        blocks[b] = (scalar(1.0) + h * alpha[block_row[b]]) * mass_blocks[b]

    @kernel()
    def project_fixed_blocks(
        block_row: wp.array(dtype=wp.int32),
        block_col: wp.array(dtype=wp.int32),
        fixed: wp.array(dtype=wp.int32),
        blocks: wp.array(dtype=mat33),
    ):
        """Rows and columns of fixed nodes become identity (diagonal) or zero."""
        b = wp.tid()
        r = block_row[b]
        c = block_col[b]
        if touches_fixed(r, c, fixed):
            blocks[b] = fixed_block(r, c)

    @kernel()
    def lumped_mass_times(mass: wp.array(dtype=scalar), v: wp.array(dtype=vec3), out: wp.array(dtype=vec3)):
        i = wp.tid()
        out[i] = mass[i] * v[i]

    @kernel()
    def step_rhs(
        f_el: wp.array(dtype=vec3),
        f_ext: wp.array(dtype=vec3),
        f_cable: wp.array(dtype=vec3),
        Kw: wp.array(dtype=vec3),
        Mv: wp.array(dtype=vec3),
        Mv_n: wp.array(dtype=vec3),
        fixed: wp.array(dtype=wp.int32),
        h: scalar,
        alpha: wp.array(dtype=scalar),
        rhs: wp.array(dtype=vec3),
    ):
        """rhs = h (f_el + f_ext + f_cable - a_i (M v)_i - K w) - (M v - M v_n), zero on fixed nodes;
        a_i = alpha[i] the Rayleigh mass coefficient of node i [1/s] (M is block-diagonal over the
        robots of a batch, so a_i (M v)_i is (diag(a) M v)_i)."""
        i = wp.tid()
        if fixed[i] != 0:
            rhs[i] = vec3()
        else:
            rhs[i] = h * (f_el[i] + f_ext[i] + f_cable[i] - alpha[i] * Mv[i] - Kw[i]) - (Mv[i] - Mv_n[i])

    @kernel()
    def damping_work_vector(
        v: wp.array(dtype=vec3),
        q_n: wp.array(dtype=vec3),
        y: wp.array(dtype=vec3),
        h: scalar,
        beta: wp.array(dtype=scalar),
        out: wp.array(dtype=vec3),
    ):
        """w = b_i v + (q_n + h v - y), b_i = beta[i] the Rayleigh stiffness coefficient of node i [s]:
        K w gathers the stiffness damping and the implicit position term (K is block-diagonal over
        the robots of a batch, so K diag(b) v is diag(b) K v)."""
        i = wp.tid()
        out[i] = beta[i] * v[i] + (q_n[i] + h * v[i] - y[i])

    @kernel()
    def update_state(
        v_k: wp.array(dtype=vec3),
        dv: wp.array(dtype=vec3),
        q_n: wp.array(dtype=vec3),
        fixed: wp.array(dtype=wp.int32),
        h: scalar,
        v_out: wp.array(dtype=vec3),
        q_out: wp.array(dtype=vec3),
    ):
        i = wp.tid()
        vi = v_k[i] + dv[i]
        if fixed[i] != 0:
            vi = vec3()
        v_out[i] = vi
        q_out[i] = q_n[i] + h * vi

    @kernel()
    def check_finite(v: wp.array(dtype=vec3), limit: scalar, step: wp.array(dtype=wp.int32),
                     flag: wp.array(dtype=wp.int32)):
        """flag[0] <- the first step (the device step counter step[0]) at which a velocity is NaN
        or above `limit` [m/s]."""
        i = wp.tid()
        s = wp.length(v[i])
        if not (s <= limit):
            wp.atomic_min(flag, 0, step[0])

    @kernel()
    def advance_step(step: wp.array(dtype=wp.int32)):
        # step[0]: steps since reset_counter; step[1]: solutions since reset_history (capped, never
        # overflowing; the guesses read min(step[1], solutions they use))
        step[0] = step[0] + 1
        step[1] = wp.min(step[1] + 1, 1 << 30)

    @kernel()
    def extrapolate_guess(dv: wp.array(dtype=vec3), dv_1: wp.array(dtype=vec3), dv_2: wp.array(dtype=vec3),
                          order: int, step: wp.array(dtype=wp.int32)):
        # one thread per node: the next solve's initial guess from the last solutions s_n (in dv),
        # s_{n-1} (dv_1) and s_{n-2} (dv_2), the polynomial of degree order - 1 through as many of
        # them as there are (step[1]): s_n, 2 s_n - s_{n-1} or 3 s_n - 3 s_{n-1} + s_{n-2}; order 0
        # starts from zero. The history then shifts by one.
        i = wp.tid()
        s0 = dv[i]
        s1 = dv_1[i]
        k = wp.min(order, step[1])
        g = s0
        if order == 0:
            g = vec3()
        elif k == 2:
            g = scalar(2.0) * s0 - s1
        elif k >= 3:
            g = scalar(3.0) * (s0 - s1) + dv_2[i]
        dv_2[i] = s1
        dv_1[i] = s0
        dv[i] = g

    return dict(
        vec3=vec3,
        mat33=mat33,
        polar_rotation=polar_rotation,
        corotated_forces=corotated_forces,
        tangent_blocks=tangent_blocks,
        gather_blocks=gather_blocks,
        mass_step_blocks=mass_step_blocks,
        project_fixed_blocks=project_fixed_blocks,
        lumped_mass_times=lumped_mass_times,
        step_rhs=step_rhs,
        damping_work_vector=damping_work_vector,
        update_state=update_state,
        check_finite=check_finite,
        advance_step=advance_step,
        extrapolate_guess=extrapolate_guess,
    )
