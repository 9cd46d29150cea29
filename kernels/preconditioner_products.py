"""Warp kernels of the rotated rest-inverse preconditioner (warpsoft.solvers.preconditioners).

The corotated step matrix is A(q) = (1 + h a) M + (h b + h^2) sum_e R_e K_e R_e^T: it
changes with the element rotations R_e only. With one rotation per node, R_i (the polar
factor of the volume-weighted sum of the rotations of the tetrahedra around node i),
A(q) ~ R A_0 R^T, R = blockdiag(R_i), and the preconditioner applies

    z = R A_0^{-1} R^T r

with A_0^{-1} the dense inverse of the rest-shape matrix, computed once on the host and
shared by the robots of a batch that have the same mesh (kernels one thread per node, per
tetrahedron, or per (column chunk, robot group, DOF) for the dense product; for large batches
the product is a tiled matrix-matrix product over the robots' right-hand sides instead).
"""

import functools
from typing import Any

import numpy as np
import warp as wp

from warpsoft.kernels import kernel
from warpsoft.kernels.conjugate_gradient import group_robot_step_func, robot_step_func
from warpsoft.kernels.corotated import fem_kernels


@functools.lru_cache(maxsize=None)
def precond_kernels(scalar, pscalar, robots_per_thread):
    """Kernels for state scalar type `scalar`, stored-inverse type `pscalar` and
    `robots_per_thread` (RB) robots sharing each load of the inverse."""
    fk = fem_kernels(scalar)
    vec3, mat33 = fk["vec3"], fk["mat33"]
    polar_rotation = fk["polar_rotation"]
    RB = int(robots_per_thread)
    robot_step = robot_step_func(scalar)

    @kernel()
    def accumulate_rotations(tets: wp.array2d(dtype=wp.int32), weight: wp.array(dtype=scalar),
                             rot: wp.array(dtype=mat33), acc: wp.array(dtype=mat33)):
        # one thread per tetrahedron: acc_i += w_e R_e for its four nodes (w_e: volume / mean volume)
        e = wp.tid()
        w = weight[e] * rot[e]
        for j in range(4):
            wp.atomic_add(acc, tets[e, j], w)

    @kernel()
    def nodal_rotations(acc: wp.array(dtype=mat33), iterations: int, out: wp.array(dtype=mat33)):
        # one thread per node: R_i = polar factor of sum_e V_e R_e
        i = wp.tid()
        out[i] = polar_rotation(acc[i], iterations)

    vecRB = wp.types.vector(RB, scalar)

    @wp.func
    def rotated_axpby(R: mat33, x: vec3, alpha: scalar, beta: scalar, y: wp.array(dtype=vec3), p: int):
        # alpha R x + beta y[p]  (the LinearOperator convention of warp.optim.linear; y unread at beta = 0)
        rx = alpha * (R * x)
        if beta == scalar(0.0):
            return rx
        return rx + beta * y[p]

    @kernel()
    def rotate_transpose(R: wp.array(dtype=mat33), x: wp.array(dtype=vec3), nodes_per_robot: int,
                         groups: int, out: wp.array(dtype=scalar)):
        # one thread per node p of the batch (robot b, node a): y = R_p^T x_p, stored DOF-major,
        # robots interleaved: entry k of vector j groups + g is y of robot b = g RB + k at its DOF
        # j = 3 a + c, so that one load brings a DOF of RB robots (entries of missing robots stay
        # zero). `out` is that vecRB array as flat scalars: each thread stores only its own
        # components (the robots of a group are other threads)
        p = wp.tid()
        b = p // nodes_per_robot
        a = p - b * nodes_per_robot
        y = wp.transpose(R[p]) * x[p]
        g = b // RB
        k = b - g * RB
        for c in range(3):
            out[((3 * a + c) * groups + g) * RB + k] = y[c]

    @kernel()
    def rotate_transpose_nodes(R: wp.array(dtype=mat33), x: wp.array(dtype=vec3), out: wp.array(dtype=vec3)):
        # out_i = R_i^T x_i (one thread per node; the gemm product's input, robot-major)
        i = wp.tid()
        out[i] = wp.transpose(R[i]) * x[i]

    @kernel()
    def rotate_axpby(R: wp.array(dtype=mat33), x: wp.array(dtype=vec3), y: wp.array(dtype=vec3),
                     alpha: scalar, beta: scalar, z: wp.array(dtype=vec3)):
        # z_i = alpha R_i x_i + beta y_i
        i = wp.tid()
        z[i] = rotated_axpby(R[i], x[i], alpha, beta, y, i)

    @kernel()
    def two_level_axpby(D: wp.array(dtype=mat33), r: wp.array(dtype=vec3), R: wp.array(dtype=mat33),
                        x: wp.array(dtype=vec3), y: wp.array(dtype=vec3), alpha: scalar, beta: scalar,
                        z: wp.array(dtype=vec3)):
        # z_i = alpha (D_i r_i + R_i x_i) + beta y_i (the two-level preconditioner's two terms)
        i = wp.tid()
        z[i] = rotated_axpby(R[i], x[i], alpha, beta, y, i) + alpha * (D[i] * r[i])

    @kernel()
    def dense_apply(P: wp.array2d(dtype=pscalar), x: wp.array(dtype=vecRB), n: int, chunk: int,
                    groups: int, num_robots: int, out: wp.array(dtype=scalar), cg_S: wp.array2d(dtype=scalar),
                    cg_F: wp.array(dtype=wp.int32), cg_tol_sq: scalar, cg_step: int):
        # out[b n + i] += sum_{j in chunk c} P[j, i] x_b[j] for the RB robots b = g RB + k of group g
        # (x as rotate_transpose stores it). P is symmetric: thread i reads column i, so a warp's
        # loads of row j are contiguous; one load of P serves RB robots. With cg_step, thread
        # (0, g, 0) also takes the fused CG's robot_step for the robots of group g (kernels/conjugate_gradient.py).
        c, g, i = wp.tid()
        j0 = c * chunk
        j1 = wp.min(j0 + chunk, n)
        acc = vecRB()
        for j in range(j0, j1):
            acc = acc + scalar(P[j, i]) * x[j * groups + g]
        for k in range(RB):
            b = g * RB + k
            if b < num_robots:
                wp.atomic_add(out, b * n + i, acc[k])
                if cg_step != 0 and c == 0 and i == 0:
                    robot_step(b, cg_S, cg_F, cg_tol_sq, num_robots)

    return dict(vecRB=vecRB, accumulate_rotations=accumulate_rotations, nodal_rotations=nodal_rotations,
                rotate_transpose=rotate_transpose, rotate_transpose_nodes=rotate_transpose_nodes,
                rotate_axpby=rotate_axpby, two_level_axpby=two_level_axpby, dense_apply=dense_apply)


@functools.lru_cache(maxsize=None)
def _group_add_func(scalar, RB):
    """add_to_group(out, acc, g, num_robots, n, i): out[b n + i] += acc[q] for the robots
    b = g RB + q of group g (DOF i < n only), the packed products' scatter."""
    vecRB = wp.types.vector(RB, scalar)

    @wp.func
    def add_to_group(out: wp.array(dtype=scalar), acc: vecRB, g: int, num_robots: int, n: int, i: int):
        if i < n:
            for q in range(RB):
                b = g * RB + q
                if b < num_robots:
                    wp.atomic_add(out, b * n + i, acc[q])

    return add_to_group


@functools.lru_cache(maxsize=None)
def packed_symmetric_kernel(scalar, pscalar, robots_per_thread, block, stage_x=False, blocks_per_group=1):
    """out += P x for a symmetric P stored as its upper-triangle blocks (block x block, zero past
    the last row), half the bytes of the full matrix. One thread block of `block` threads per
    stored block (I, J) and robot group g (launch dims (blocks, groups, block), block_dim =
    block): the block goes to shared memory once; lane c adds column c's dot with x_I to z_J
    and, off the diagonal, row c's dot with x_J to z_I. x is stored as for dense_apply, padded
    to whole blocks; rows are read in a rotated order so the lanes hit distinct banks. With
    cg_step, thread (0, g, 0) also takes the fused CG's robot_step (as dense_apply).

    stage_x: the two segments x_I, x_J go to shared memory with the block (x then passed as the
    2D scalar view (rows, groups RB) of the same array) and both inner loops are unrolled, so a
    lane's 2 T products read shared memory only instead of T dependent loads from L1/L2 each.

    blocks_per_group: W stored blocks per thread block (W T threads, launch dims
    (ceil(blocks / W), groups, W T)): the W blocks go to shared memory as one tile, each lane
    group of T threads takes one, x is read from global memory in unrolled loops (independent
    loads). More threads per thread block, for occupancy where one warp per block limits it."""
    T = int(block)
    if int(blocks_per_group) > 1:
        return _packed_grouped_kernel(scalar, pscalar, int(robots_per_thread), T, int(blocks_per_group))
    if stage_x:
        return _packed_staged_kernel(scalar, pscalar, int(robots_per_thread), T)
    RB = int(robots_per_thread)
    vecRB = wp.types.vector(RB, scalar)
    group_robot_step = group_robot_step_func(scalar, RB)

    add_to_group = _group_add_func(scalar, RB)

    @kernel()
    def packed_symmetric_apply(Pb: wp.array2d(dtype=pscalar), block_row: wp.array(dtype=wp.int32),
                               block_col: wp.array(dtype=wp.int32), x: wp.array(dtype=vecRB), n: int,
                               groups: int, num_robots: int, out: wp.array(dtype=scalar),
                               cg_S: wp.array2d(dtype=scalar), cg_F: wp.array(dtype=wp.int32), cg_tol_sq: scalar,
                               cg_step: int):
        k, g, c = wp.tid()
        if cg_step != 0 and k == 0 and c == 0:  # the fused CG's robot_step, as in dense_apply
            group_robot_step(g, cg_S, cg_F, cg_tol_sq, num_robots)
        a = wp.tile_load(Pb, shape=(T, T), offset=(k * T, 0), storage="shared")
        I = block_row[k]
        J = block_col[k]
        acc = vecRB()
        for r in range(T):
            acc = acc + scalar(a[r, c]) * x[(I * T + r) * groups + g]
        add_to_group(out, acc, g, num_robots, n, J * T + c)
        if I != J:
            acc2 = vecRB()
            for t in range(T):
                cc = (t + c) % T
                acc2 = acc2 + scalar(a[c, cc]) * x[(J * T + cc) * groups + g]
            add_to_group(out, acc2, g, num_robots, n, I * T + c)

    return packed_symmetric_apply


def _packed_staged_kernel(scalar, pscalar, RB, T):
    """packed_symmetric_kernel's stage_x form (see there)."""
    vecRB = wp.types.vector(RB, scalar)
    group_robot_step = group_robot_step_func(scalar, RB)

    add_to_group = _group_add_func(scalar, RB)

    @kernel(module_options={"max_unroll": T * RB})
    def packed_staged_apply(Pb: wp.array2d(dtype=pscalar), block_row: wp.array(dtype=wp.int32),
                            block_col: wp.array(dtype=wp.int32), x: wp.array2d(dtype=scalar), n: int,
                            groups: int, num_robots: int, out: wp.array(dtype=scalar),
                            cg_S: wp.array2d(dtype=scalar), cg_F: wp.array(dtype=wp.int32), cg_tol_sq: scalar,
                            cg_step: int):
        k, g, c = wp.tid()
        if cg_step != 0 and k == 0 and c == 0:
            group_robot_step(g, cg_S, cg_F, cg_tol_sq, num_robots)
        I = block_row[k]
        J = block_col[k]
        a = wp.tile_load(Pb, shape=(T, T), offset=(k * T, 0), storage="shared")
        xi = wp.tile_load(x, shape=(T, RB), offset=(I * T, g * RB), storage="shared")
        xj = wp.tile_load(x, shape=(T, RB), offset=(J * T, g * RB), storage="shared")
        acc = vecRB()
        for r in range(T):
            arc = scalar(a[r, c])
            for q in range(RB):
                acc[q] = acc[q] + arc * xi[r, q]
        add_to_group(out, acc, g, num_robots, n, J * T + c)
        if I != J:
            acc2 = vecRB()
            for t in range(T):
                cc = (t + c) % T
                act = scalar(a[c, cc])
                for q in range(RB):
                    acc2[q] = acc2[q] + act * xj[cc, q]
            add_to_group(out, acc2, g, num_robots, n, I * T + c)

    return packed_staged_apply


def _packed_grouped_kernel(scalar, pscalar, RB, T, W):
    """packed_symmetric_kernel's blocks_per_group form (see there)."""
    vecRB = wp.types.vector(RB, scalar)
    group_robot_step = group_robot_step_func(scalar, RB)
    WT = W * T

    add_to_group = _group_add_func(scalar, RB)

    @kernel(module_options={"max_unroll": T * RB})
    def packed_grouped_apply(Pb: wp.array2d(dtype=pscalar), block_row: wp.array(dtype=wp.int32),
                             block_col: wp.array(dtype=wp.int32), x: wp.array(dtype=vecRB), n: int,
                             groups: int, num_robots: int, out: wp.array(dtype=scalar),
                             cg_S: wp.array2d(dtype=scalar), cg_F: wp.array(dtype=wp.int32), cg_tol_sq: scalar,
                             cg_step: int):
        kk, g, t = wp.tid()
        if cg_step != 0 and kk == 0 and t == 0:
            group_robot_step(g, cg_S, cg_F, cg_tol_sq, num_robots)
        a = wp.tile_load(Pb, shape=(WT, T), offset=(kk * WT, 0), storage="shared")
        w = t // T
        c = t - w * T
        k = kk * W + w
        if k < block_row.shape[0]:
            I = block_row[k]
            J = block_col[k]
            acc = vecRB()
            for r in range(T):
                acc = acc + scalar(a[w * T + r, c]) * x[(I * T + r) * groups + g]
            add_to_group(out, acc, g, num_robots, n, J * T + c)
            if I != J:
                acc2 = vecRB()
                for u in range(T):
                    cc = (u + c) % T
                    acc2 = acc2 + scalar(a[w * T + c, cc]) * x[(J * T + cc) * groups + g]
                add_to_group(out, acc2, g, num_robots, n, I * T + c)

    return packed_grouped_apply


@functools.lru_cache(maxsize=None)
def tile_product_func(scalar, tile_m, tile_n, tile_k, precision="default"):
    """tile_product(A, B, a_row, a_col, b_row, b_col, k_tiles): the (tile_m x tile_n) tile
    sum_k A[a_row:+tile_m, a_col + k:+tile_k] B[b_row + k:+tile_k, b_col:+tile_n] over k_tiles
    inner tiles (k stepping by tile_k), loads past the arrays' ends reading zeros; the inner loop
    of the tile gemm and grouped gemm kernels. precision: wp.tile_matmul's "default" or "tf32"."""
    TM, TN, TK = int(tile_m), int(tile_n), int(tile_k)
    if precision not in ("default", "tf32"):
        raise ValueError(f"tile gemm precision must be 'default' or 'tf32'; got {precision!r}")
    TF32 = precision == "tf32"

    @wp.func
    def tile_product(A: wp.array2d(dtype=scalar), B: wp.array2d(dtype=scalar), a_row: int, a_col: int, b_row: int,
                     b_col: int, k_tiles: int):
        acc = wp.tile_zeros(shape=(TM, TN), dtype=scalar)
        for k in range(k_tiles):
            a = wp.tile_load(A, shape=(TM, TK), offset=(a_row, a_col + k * TK))
            b = wp.tile_load(B, shape=(TK, TN), offset=(b_row + k * TK, b_col))
            if wp.static(TF32):  # the argument must be a literal
                wp.tile_matmul(a, b, acc, precision="tf32")
            else:
                wp.tile_matmul(a, b, acc)
        return acc

    return tile_product


@functools.lru_cache(maxsize=None)
def tile_gemm_kernel(scalar, tile_m, tile_n, tile_k, precision="default"):
    """C = A B for dense row-major A (M x K) and B (K x N) of type `scalar`, one thread block per
    (tile_m x tile_n) tile of C, launched with wp.launch_tiled over (ceil(M/tile_m),
    ceil(N/tile_n)). Tiles that stick out of the arrays load zeros and store nothing, so no size
    need be a multiple of a tile. The batched preconditioner product P [x_1 ... x_B]: one load of
    a tile of P serves tile_n robots from shared memory.

    precision: wp.tile_matmul's "default" (the tiles' type) or "tf32" (float32 only: tensor-core
        products of inputs rounded to TF32's 11 significant bits; float32 on the CPU). The
        preconditioner uses "default"; "tf32" is here for scripts/bench_gemm.py (BENCHMARKS.md)."""
    TM, TN, TK = int(tile_m), int(tile_n), int(tile_k)
    tile_product = tile_product_func(scalar, TM, TN, TK, precision)

    @kernel()
    def tile_gemm(A: wp.array2d(dtype=scalar), B: wp.array2d(dtype=scalar), k_tiles: int,
                  C: wp.array2d(dtype=scalar)):
        i, j = wp.tid()
        wp.tile_store(C, tile_product(A, B, i * TM, 0, 0, j * TN, k_tiles), offset=(i * TM, j * TN))

    return tile_gemm


@functools.lru_cache(maxsize=None)
def gather_columns_kernel(scalar):
    """dst[b, i] = src[b, index[i]] (launch dims (rows, columns)): a permutation of the columns of
    the robots' rows, into and out of the HODLR form's DOF order."""

    @kernel()
    def gather_columns(src: wp.array2d(dtype=scalar), index: wp.array(dtype=wp.int32),
                       dst: wp.array2d(dtype=scalar)):
        b, i = wp.tid()
        dst[b, i] = src[b, index[i]]

    return gather_columns


@functools.lru_cache(maxsize=None)
def grouped_gemm_kernel(scalar, tile_m, tile_n, tile_k):
    """C[:, c_col[p] + j] += sum_k A[:, a_col[p] + k] B[b_row[p] + k, j] (k < k_tiles[p] tile_k) for
    every problem p: many products of column blocks of A with stacked right factors, one launch,
    launched with wp.launch_tiled over (ceil(M/tile_m), N/tile_n, problems) where N is the problems'
    (padded) output width. Partial tiles are summed into C by tile atomics (C must be zeroed
    first), so a padded right factor (zero rows past its block's columns, zero columns past its
    outputs) reads its neighbours' entries of A only against zeros and adds only zeros to its
    neighbours' entries of C, and one product may be split over several problems, each a
    contiguous part of its inner dimension (grouped_problems). The HODLR rest inverse's product
    (warpsoft.solvers.experimental.hodlr)."""
    TM, TN = int(tile_m), int(tile_n)
    tile_product = tile_product_func(scalar, tile_m, tile_n, tile_k)

    @kernel()
    def grouped_gemm(A: wp.array2d(dtype=scalar), a_col: wp.array(dtype=wp.int32), B: wp.array2d(dtype=scalar),
                     b_row: wp.array(dtype=wp.int32), k_tiles: wp.array(dtype=wp.int32),
                     C: wp.array2d(dtype=scalar), c_col: wp.array(dtype=wp.int32)):
        i, j, p = wp.tid()
        acc = tile_product(A, B, i * TM, a_col[p], b_row[p], j * TN, k_tiles[p])
        wp.tile_atomic_add(C, acc, offset=(i * TM, c_col[p] + j * TN))

    return grouped_gemm


def grouped_problems(a_col, c_col, rows_per_problem, tile_k, max_k_tiles=None):
    """The grouped gemm's problems (a_col, b_row, k_tiles, c_col), int32 arrays, for products whose
    right factors are stacked `rows_per_problem` rows apart (a multiple of `tile_k`): problem p of
    the input reads A's columns a_col[p]: and B's rows p rows_per_problem: and adds into C's columns
    c_col[p]:. With `max_k_tiles` each is split into the fewest near-equal parts of at most that
    many inner tiles (contiguous ranges of its inner dimension, their partial tiles summed by the
    kernel's atomics): more thread blocks, each with a shorter chain of tile loads, for the same
    multiply-adds. None or 0: no split."""
    if rows_per_problem % tile_k:
        raise ValueError(f"grouped gemm: {rows_per_problem} rows per problem is not a multiple of tile_k = {tile_k}")
    total = rows_per_problem // tile_k
    parts = 1 if not max_k_tiles else -(-total // int(max_k_tiles))
    bounds = np.round(np.arange(parts + 1) * total / parts).astype(np.int64)  # near-equal, in whole tiles
    start = bounds[:-1] * tile_k  # each part's first inner index within its problem, parts of a problem adjacent
    a = (np.asarray(a_col)[:, None] + start).ravel()
    b = (np.arange(len(a_col))[:, None] * rows_per_problem + start).ravel()
    k = np.tile(np.diff(bounds), len(a_col))
    c = np.repeat(np.asarray(c_col), parts)
    return tuple(v.astype(np.int32) for v in (a, b, k, c))


@functools.lru_cache(maxsize=None)
def row_dot_kernel(scalar):
    """C[b, j] = sum_i W[j, i] X[b, i]: one thread block per (row j of W, row b of X), its threads
    striding over i and summing in shared memory (launch dims (rows of W, rows of X, block_dim)).
    The two-level preconditioner's restriction V^T (R^T r) for few robots, where a tile gemm would
    leave the inner dimension (all DOFs of a robot) to one thread block."""

    @kernel()
    def row_dot(W: wp.array2d(dtype=scalar), X: wp.array2d(dtype=scalar), C: wp.array2d(dtype=scalar)):
        j, b, lane = wp.tid()
        acc = scalar(0.0)
        for i in range(lane, W.shape[1], wp.block_dim()):
            acc = acc + W[j, i] * X[b, i]
        t = wp.tile_sum(wp.tile(acc))
        if lane == 0:
            C[b, j] = t[0]

    return row_dot


@kernel()
def cast_copy(src: wp.array(dtype=Any), dst: wp.array(dtype=Any)):
    """dst_i = src_i in dst's scalar type (one thread per entry): the gemm product's rows to and
    from the stored inverse's type."""
    i = wp.tid()
    dst[i] = dst.dtype(src[i])


@kernel()
def invert_diagonal_blocks(values: wp.array(dtype=Any), diag: wp.array(dtype=wp.int32), out: wp.array(dtype=Any)):
    """Block Jacobi: out_i = inverse of the diagonal block values[diag[i]] (one thread per node)."""
    i = wp.tid()
    out[i] = wp.inverse(values[diag[i]])


@kernel()
def count_solve(its: wp.array(dtype=int), r_norm_sq: wp.array(dtype=Any), atol_sq: wp.array(dtype=Any),
                counts: wp.array(dtype=wp.int64)):
    """After a device-side CG solve (one thread per robot): counts[0] += its iterations,
    counts[1] += its robots left above the tolerance."""
    b = wp.tid()
    if b == 0:
        counts[0] = counts[0] + wp.int64(its[0])
    if r_norm_sq[b] > atol_sq[b]:
        wp.atomic_add(counts, 1, wp.int64(1))
