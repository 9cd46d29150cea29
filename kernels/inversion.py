"""Inverted elements: one thread per tetrahedron counts those whose current signed volume is
<= 0 (det F <= 0, the element turned inside out or flat), with an atomic add into one slot of a
per-step count array, so that a run can read the counts of many steps back at once.

NaN volumes are not counted (a NaN state is the divergence check's business).
"""

import functools

import warp as wp

from warpsoft.kernels import kernel


@functools.lru_cache(maxsize=None)
def inversion_kernels(scalar):
    """The inversion-count kernel for one Warp scalar type (wp.float32 or wp.float64)."""
    vec3 = wp.types.vector(3, scalar)

    @kernel()
    def count_inverted(q: wp.array(dtype=vec3), tets: wp.array2d(dtype=wp.int32), slot: int,
                       counts: wp.array(dtype=wp.int32)):
        e = wp.tid()
        x0 = q[tets[e, 0]]
        v = wp.dot(wp.cross(q[tets[e, 1]] - x0, q[tets[e, 2]] - x0), q[tets[e, 3]] - x0)
        if v <= scalar(0.0):
            wp.atomic_add(counts, slot, 1)

    return dict(count_inverted=count_inverted)
