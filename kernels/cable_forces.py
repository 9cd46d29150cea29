"""Warp kernels of force-driven cables (SoftRobots' CableConstraint, paper eq. 1).

A cable is a polyline of routing points. An embedded point follows its
tetrahedron by barycentric weights, x_p = sum_i w_i x_{n_i}; a pull point is
fixed in space. With tension u [N] the cable's potential is u l(q), l the
polyline length, so the force is -u dl/dq: every point is pulled towards its
neighbours along the cable, and the forces go to the element's nodes by the
barycentric weights. One thread per cable segment.
"""

import functools

import warp as wp

from warpsoft.kernels import kernel


@functools.lru_cache(maxsize=None)
def cable_kernels(scalar):
    vec3 = wp.types.vector(3, scalar)
    vec4 = wp.types.vector(4, scalar)

    @wp.func
    def point_position(
        x: wp.array(dtype=vec3),
        p: int,
        point_nodes: wp.array2d(dtype=wp.int32),
        point_weights: wp.array(dtype=vec4),
        point_rest: wp.array(dtype=vec3),
    ):
        if point_nodes[p, 0] < 0:
            return point_rest[p]
        w = point_weights[p]
        return (w[0] * x[point_nodes[p, 0]] + w[1] * x[point_nodes[p, 1]]
                + w[2] * x[point_nodes[p, 2]] + w[3] * x[point_nodes[p, 3]])

    @wp.func
    def scatter(
        f: wp.array(dtype=vec3),
        p: int,
        force: vec3,
        point_nodes: wp.array2d(dtype=wp.int32),
        point_weights: wp.array(dtype=vec4),
    ):
        if point_nodes[p, 0] >= 0:
            w = point_weights[p]
            for k in range(4):
                wp.atomic_add(f, point_nodes[p, k], w[k] * force)

    @kernel()
    def cable_forces(
        x: wp.array(dtype=vec3),
        seg_a: wp.array(dtype=wp.int32),
        seg_b: wp.array(dtype=wp.int32),
        seg_cable: wp.array(dtype=wp.int32),
        point_nodes: wp.array2d(dtype=wp.int32),
        point_weights: wp.array(dtype=vec4),
        point_rest: wp.array(dtype=vec3),
        tension: wp.array(dtype=scalar),
        f: wp.array(dtype=vec3),
        length: wp.array(dtype=scalar),
    ):
        """f += u (t at a, -t at b) for the segment a->b, t its unit vector; length[c] += |x_b - x_a|."""
        s = wp.tid()
        a = seg_a[s]
        b = seg_b[s]
        xa = point_position(x, a, point_nodes, point_weights, point_rest)
        xb = point_position(x, b, point_nodes, point_weights, point_rest)
        d = xb - xa
        ls = wp.length(d)
        c = seg_cable[s]
        wp.atomic_add(length, c, ls)
        if ls > scalar(0.0):
            t = d / ls
            u = tension[c]
            scatter(f, a, u * t, point_nodes, point_weights)
            scatter(f, b, -u * t, point_nodes, point_weights)

    @kernel()
    def actuation_columns(
        x: wp.array(dtype=vec3),
        seg_a: wp.array(dtype=wp.int32),
        seg_b: wp.array(dtype=wp.int32),
        seg_cable: wp.array(dtype=wp.int32),
        point_nodes: wp.array2d(dtype=wp.int32),
        point_weights: wp.array(dtype=vec4),
        point_rest: wp.array(dtype=vec3),
        U: wp.array2d(dtype=vec3),
    ):
        """U[c] += the force of cable c per unit tension, H(x)^T e_c [N/N] (U zeroed before)."""
        s = wp.tid()
        a = seg_a[s]
        b = seg_b[s]
        d = point_position(x, b, point_nodes, point_weights, point_rest) - point_position(
            x, a, point_nodes, point_weights, point_rest)
        ls = wp.length(d)
        if ls > scalar(0.0):
            t = d / ls
            f = U[seg_cable[s]]
            scatter(f, a, t, point_nodes, point_weights)
            scatter(f, b, -t, point_nodes, point_weights)

    return dict(vec3=vec3, vec4=vec4, cable_forces=cable_forces, actuation_columns=actuation_columns)
