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


@functools.lru_cache(maxsize=None)
def controller_kernels(scalar):
    vec3 = wp.types.vector(3, scalar)

    @wp.kernel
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
        n = Wv.shape[0]
        r_v = Wv.shape[1]
        start = c * chunk
        end = wp.min(start + chunk, n)
        s = scalar(0.0)
        if k < r_v:
            for i in range(start, end):
                s += Wv[i, k] * v[i // 3][i % 3]
        else:
            kd = k - r_v
            for i in range(start, end):
                node = i // 3
                a = i % 3
                s += Wd[i, kd] * (q[node][a] + h * v[node][a] - q_eq[node][a])
        wp.atomic_add(xi, k, s)

    @wp.kernel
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
        sat = 0
        if s < u_min[c]:
            s = u_min[c]
            sat = 1
        if s > u_max[c]:
            s = u_max[c]
            sat = 1
        u[c] = s
        saturated[c] = sat
        if sat != 0:
            wp.atomic_add(saturated_count, c, 1)

    return dict(reduced_state=reduced_state, feedback_tensions=feedback_tensions)
