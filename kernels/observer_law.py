"""Warp kernels of the reduced observer in the loop (warpsoft.control.output_feedback), per step on the
simulation's device, no host round trip except the sensors' noise (a p-vector uploaded per step):

    y_k   = sensors(q_k, v_k) + noise_k                 (one thread per output)
    nu_k  = y_k - y0 - C_r xi_k                         (the innovation, same thread)
    u_k   = clamp(u0 + L xi_k, u_min, u_max)            (the state feedback's kernel, feedback_law.py)
    xi_{k+1} = A_d xi_k + B_d (u_k - u0) + G nu_k       (one thread per reduced coordinate)

An output is a marker's position or velocity component (kind 0 / 1: the barycentric sum over the 4
nodes of its point) or a cable's length (kind 2: the sum of its segments' lengths, the segments
[seg_start, seg_end) of the sensor's point table, a point with node -1 being a fixed pull point at
its rest position), as warpsoft.sim.sensors measures them on the host and kernels/cable_forces.py
embeds cable points. Every sum runs in a fixed order in one thread (no atomics): the result does
not depend on scheduling.
"""
import functools

import warp as wp

from warpsoft.kernels import kernel


@functools.lru_cache(maxsize=None)
def observer_kernels(scalar):
    vec3 = wp.types.vector(3, scalar)
    vec4 = wp.types.vector(4, scalar)

    @wp.func
    def point_at(x: wp.array(dtype=vec3), p: int, nodes: wp.array2d(dtype=wp.int32), weights: wp.array(dtype=vec4),
                 rest: wp.array(dtype=vec3)):
        if nodes[p, 0] < 0:
            return rest[p]
        w = weights[p]
        return w[0] * x[nodes[p, 0]] + w[1] * x[nodes[p, 1]] + w[2] * x[nodes[p, 2]] + w[3] * x[nodes[p, 3]]

    @kernel()
    def measure_innovation(
        q: wp.array(dtype=vec3),
        v: wp.array(dtype=vec3),
        kind: wp.array(dtype=wp.int32),
        point: wp.array(dtype=wp.int32),
        axis: wp.array(dtype=wp.int32),
        seg_start: wp.array(dtype=wp.int32),
        seg_end: wp.array(dtype=wp.int32),
        nodes: wp.array2d(dtype=wp.int32),
        weights: wp.array(dtype=vec4),
        rest: wp.array(dtype=vec3),
        noise: wp.array(dtype=scalar),
        y0: wp.array(dtype=scalar),
        C_r: wp.array2d(dtype=scalar),
        xi: wp.array(dtype=scalar),
        y: wp.array(dtype=scalar),
        nu: wp.array(dtype=scalar),
    ):
        """y[o] = output o at (q, v) plus noise[o]; nu[o] = y[o] - y0[o] - (C_r xi)[o]."""
        o = wp.tid()
        k = kind[o]
        val = scalar(0.0)
        if k == 0:
            val = point_at(q, point[o], nodes, weights, rest)[axis[o]]
        elif k == 1:
            p = point[o]
            w = weights[p]
            vp = w[0] * v[nodes[p, 0]] + w[1] * v[nodes[p, 1]] + w[2] * v[nodes[p, 2]] + w[3] * v[nodes[p, 3]]
            val = vp[axis[o]]
        else:
            for j in range(seg_start[o], seg_end[o]):
                val += wp.length(point_at(q, j + 1, nodes, weights, rest) - point_at(q, j, nodes, weights, rest))
        val = val + noise[o]
        y[o] = val
        c = scalar(0.0)
        for j in range(C_r.shape[1]):
            c += C_r[o, j] * xi[j]
        nu[o] = val - y0[o] - c

    @kernel()
    def observer_update(
        xi: wp.array(dtype=scalar),
        u: wp.array(dtype=scalar),
        u0: wp.array(dtype=scalar),
        nu: wp.array(dtype=scalar),
        A_d: wp.array2d(dtype=scalar),
        B_d: wp.array2d(dtype=scalar),
        G: wp.array2d(dtype=scalar),
        xi_next: wp.array(dtype=scalar),
    ):
        """xi_next[i] = (A_d xi)[i] + (B_d (u - u0))[i] + (G nu)[i]."""
        i = wp.tid()
        s = scalar(0.0)
        for j in range(A_d.shape[1]):
            s += A_d[i, j] * xi[j]
        for c in range(B_d.shape[1]):
            s += B_d[i, c] * (u[c] - u0[c])
        for o in range(G.shape[1]):
            s += G[i, o] * nu[o]
        xi_next[i] = s

    @kernel()
    def observer_advance(
        xi_next: wp.array(dtype=scalar),
        y: wp.array(dtype=scalar),
        slot: int,
        xi: wp.array(dtype=scalar),
        xi_history: wp.array2d(dtype=scalar),
        y_history: wp.array2d(dtype=scalar),
    ):
        """xi <- xi_next (one thread per reduced coordinate); with a history slot in range (slot >= 0)
        xi_history[slot + 1] = xi_next, and thread 0 copies y into y_history[slot]."""
        i = wp.tid()
        xi[i] = xi_next[i]
        if slot >= 0 and slot + 1 < xi_history.shape[0]:
            xi_history[slot + 1, i] = xi_next[i]
        if slot >= 0 and slot < y_history.shape[0] and i == 0:
            for o in range(y.shape[0]):
                y_history[slot, o] = y[o]

    return dict(measure_innovation=measure_innovation,
                observer_update=observer_update, observer_advance=observer_advance)
