"""Warp kernels of reduced-order state feedback (paper eq. 19, 26), evaluated
every step on the simulation's device with no host round trip:

    xi_v = Wv^T v,   xi_d = Wd^T (q + h v - q_eq)    (structure-preserving, eq. 22)
    u = clamp(u0 + L [xi_v; xi_d], u_min, u_max)

Wv, Wd are stored over all 3N DOFs (node-major; zero rows on fixed DOFs), so
the kernels index nodes directly. `h` = 0 evaluates the feedback at the
current state; h = dt at the implicit step's predicted position q + h v.
"""
import functools

import warp as wp

from warpsoft.kernels import kernel


@functools.lru_cache(maxsize=None)
def controller_kernels(scalar):
    vec3 = wp.types.vector(3, scalar)

    @wp.func
    def reduced_partial(v: wp.array(dtype=vec3), q: wp.array(dtype=vec3), q_eq: wp.array(dtype=vec3), h: scalar,
                        Wv: wp.array2d(dtype=scalar), Wd: wp.array2d(dtype=scalar), base: int, k: int, c: int,
                        chunk: int):
        """Coordinate k of W^T (v, q + h v - q_eq) over DOF chunk c of the robot whose nodes start at `base`."""
        n = Wv.shape[0]
        r_v = Wv.shape[1]
        start = c * chunk
        end = wp.min(start + chunk, n)
        s = scalar(0.0)
        if k < r_v:
            for i in range(start, end):
                s += Wv[i, k] * v[base + i // 3][i % 3]
        else:
            kd = k - r_v
            for i in range(start, end):
                node = base + i // 3
                a = i % 3
                s += Wd[i, kd] * (q[node][a] + h * v[node][a] - q_eq[node][a])
        return s

    @wp.func
    def write_limited(s: scalar, j: int, u_min: wp.array(dtype=scalar), u_max: wp.array(dtype=scalar),
                      u: wp.array(dtype=scalar), saturated: wp.array(dtype=wp.int32),
                      saturated_count: wp.array(dtype=wp.int32)):
        """u[j] = clamp(s, u_min[j], u_max[j]); saturated[j] = 1, and counted, where a limit is active."""
        v = s
        sat = 0
        if v < u_min[j]:
            v = u_min[j]
            sat = 1
        if v > u_max[j]:
            v = u_max[j]
            sat = 1
        u[j] = v
        saturated[j] = sat
        if sat != 0:
            wp.atomic_add(saturated_count, j, 1)

    @kernel()
    def reduced_state(
        v: wp.array(dtype=vec3),
        q: wp.array(dtype=vec3),
        q_eq: wp.array(dtype=vec3),
        h: scalar,
        Wv: wp.array2d(dtype=scalar),
        Wd: wp.array2d(dtype=scalar),
        chunk: int,
        xi: wp.array(dtype=scalar),
    ):
        """xi[k] += partial dot product over one chunk of DOFs (launch dims (r, chunks))."""
        k, c = wp.tid()
        wp.atomic_add(xi, k, reduced_partial(v, q, q_eq, h, Wv, Wd, 0, k, c, chunk))

    @kernel()
    def feedback_tensions(
        xi: wp.array(dtype=scalar),
        L: wp.array2d(dtype=scalar),
        u0: wp.array(dtype=scalar),
        u_min: wp.array(dtype=scalar),
        u_max: wp.array(dtype=scalar),
        u: wp.array(dtype=scalar),
        saturated: wp.array(dtype=wp.int32),
        saturated_count: wp.array(dtype=wp.int32),
    ):
        """u[c] = clamp(u0[c] + sum_k L[c, k] xi[k]); saturated[c] = 1 where a limit is active."""
        c = wp.tid()
        s = u0[c]
        for k in range(L.shape[1]):
            s += L[c, k] * xi[k]
        write_limited(s, c, u_min, u_max, u, saturated, saturated_count)

    # ---- the implicit feedback's Woodbury solve on the device (warpsoft.control.feedback)
    @kernel()
    def scale_free_columns(U: wp.array2d(dtype=vec3), fixed: wp.array(dtype=wp.int32), h: scalar):
        """U[c, i] <- h U[c, i] on free nodes, 0 on fixed ones (launch dims (m, N))."""
        c, i = wp.tid()
        if fixed[i] != 0:
            U[c, i] = vec3()
        else:
            U[c, i] = h * U[c, i]

    @kernel()
    def gain_dot(Gv: wp.array2d(dtype=scalar), Gd: wp.array2d(dtype=scalar), h: scalar,
                 saturated: wp.array(dtype=wp.int32), x: wp.array(dtype=vec3), chunk: int,
                 out: wp.array(dtype=scalar), offset: int):
        """out[offset + c] += (G x)_c over one chunk of DOFs, G = (Gv + h Gd) with saturated rows zero
        (launch dims (m, chunks))."""
        c, k = wp.tid()
        if saturated[c] != 0:
            return
        n = Gv.shape[1]
        start = k * chunk
        end = wp.min(start + chunk, n)
        s = scalar(0.0)
        for j in range(start, end):
            s += (Gv[c, j] + h * Gd[c, j]) * x[j // 3][j % 3]
        wp.atomic_add(out, offset + c, s)

    @kernel()
    def woodbury_weights(GY: wp.array(dtype=scalar), Gx: wp.array(dtype=scalar), m: int,
                         work: wp.array2d(dtype=scalar), w: wp.array(dtype=scalar)):
        """w = (I - G Y)^{-1} G x0 by Gaussian elimination with partial pivoting (one thread);
        GY[k m + c] = (G Y_k)_c."""
        for r in range(m):
            for c in range(m):
                e = -GY[c * m + r]
                if r == c:
                    e = e + scalar(1.0)
                work[r, c] = e
            work[r, m] = Gx[r]
        for col in range(m):
            piv = col
            for r in range(col + 1, m):
                if wp.abs(work[r, col]) > wp.abs(work[piv, col]):
                    piv = r
            if piv != col:
                for c in range(m + 1):
                    t = work[col, c]
                    work[col, c] = work[piv, c]
                    work[piv, c] = t
            d = work[col, col]
            for r in range(col + 1, m):
                f = work[r, col] / d
                for c in range(col, m + 1):
                    work[r, c] = work[r, c] - f * work[col, c]
        for rr in range(m):
            r = m - 1 - rr
            s = work[r, m]
            for c in range(r + 1, m):
                s -= work[r, c] * w[c]
            w[r] = s / work[r, r]

    @kernel()
    def woodbury_update(Y: wp.array2d(dtype=vec3), w: wp.array(dtype=scalar), m: int, dv: wp.array(dtype=vec3)):
        """dv_i += sum_k w_k Y[k, i] (one thread per node)."""
        i = wp.tid()
        s = dv[i]
        for k in range(m):
            s = s + w[k] * Y[k, i]
        dv[i] = s

    @kernel()
    def add_vectors(a: wp.array(dtype=scalar), b: wp.array(dtype=scalar), out: wp.array(dtype=scalar)):
        c = wp.tid()
        out[c] = a[c] + b[c]

    # ---- a batch of copies of one robot, with the single robot's bases (warpsoft.control.feedback.BatchStateFeedback)
    @kernel()
    def batch_reduced_state(
        v: wp.array(dtype=vec3),
        q: wp.array(dtype=vec3),
        q_eq: wp.array(dtype=vec3),
        h: scalar,
        Wv: wp.array2d(dtype=scalar),
        Wd: wp.array2d(dtype=scalar),
        nodes: int,
        chunk: int,
        xi: wp.array2d(dtype=scalar),
    ):
        """xi[b, k] += robot b's partial dot product over one chunk of its DOFs (launch dims (B, r, chunks));
        Wv, Wd are one robot's (3 nodes x r_v, 3 nodes x r_d), robot b's nodes are b * nodes + i."""
        b, k, c = wp.tid()
        wp.atomic_add(xi, b, k, reduced_partial(v, q, q_eq, h, Wv, Wd, b * nodes, k, c, chunk))

    @kernel()
    def batch_feedback_tensions(
        xi: wp.array2d(dtype=scalar),
        L: wp.array3d(dtype=scalar),
        u0: wp.array(dtype=scalar),
        u_min: wp.array(dtype=scalar),
        u_max: wp.array(dtype=scalar),
        u: wp.array(dtype=scalar),
        saturated: wp.array(dtype=wp.int32),
        saturated_count: wp.array(dtype=wp.int32),
    ):
        """u[b m + c] = clamp(u0[b m + c] + sum_k L[b, c, k] xi[b, k]) (launch dims (B, m))."""
        b, c = wp.tid()
        m = L.shape[1]
        j = b * m + c
        s = u0[j]
        for k in range(L.shape[2]):
            s += L[b, c, k] * xi[b, k]
        write_limited(s, j, u_min, u_max, u, saturated, saturated_count)

    return dict(reduced_state=reduced_state, feedback_tensions=feedback_tensions,
                scale_free_columns=scale_free_columns, gain_dot=gain_dot, woodbury_weights=woodbury_weights,
                woodbury_update=woodbury_update, add_vectors=add_vectors, batch_reduced_state=batch_reduced_state,
                batch_feedback_tensions=batch_feedback_tensions)
