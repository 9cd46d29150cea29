"""Warp kernels of the fused preconditioned CG (warpsoft.solvers.fused_cg).

Chronopoulos-Gear CG (Chronopoulos & Gear 1989; the "single-synchronisation" form of
Saad, Iterative Methods, 2nd ed., sec. 9.x; Ghysels & Vanroose 2014, alg. 2): both dot
products of an iteration are taken from the same vectors, so an iteration needs one
reduction phase instead of two:

    gamma_i = (r_i, u_i),  delta_i = (w_i, u_i),   u_i = M r_i,  w_i = A u_i
    beta_i  = gamma_i / gamma_{i-1},  alpha_i = gamma_i / (delta_i - beta_i gamma_i / alpha_{i-1})
              (i = 0: beta = 0, alpha = gamma / delta)
    p_i = u_i + beta_i p_{i-1},  s_i = w_i + beta_i s_{i-1}   (s_i = A p_i)
    x_{i+1} = x_i + alpha_i p_i,  r_{i+1} = r_i - alpha_i s_i

An iteration is three kernels: `cg_update` (the recurrences, r.r, and the preconditioner's
input R^T r), the preconditioner product (whose one thread per robot also takes the robot's
convergence test and rolls its scalars over: `robot_step`), and `cg_matvec` (w = A u with
u = PA Y (+ PB YB) read on the fly, PA Y being R y for the rotated rest inverse, D^{-1} r for block
Jacobi and D^{-1} r + R y for the two-level preconditioner, and the two dot products; its thread 0 sets the loop condition), either one thread
per node (block row, MATVEC_ROWS) or one thread per nonzero 3x3 block (MATVEC_BLOCKS: w summed by
atomics, delta = sum over blocks of u_i . A_ij u_j, for more threads on small meshes) or one thread per
block on or above the diagonal (MATVEC_UPPER: A is symmetric, so each such block A_ij adds A_ij u_j to
w_i and A_ij^T u_i to w_j, and only half the blocks are read). Every robot of a
batch has its own scalars (row b of S) and stops on its own test (its flag F[b]); robots
never couple. The per-node kernels run one thread per node in blocks of `wp.block_dim()`
threads: a block that lies within one robot sums its dot products in shared memory first
(one atomic per block), a block across two robots adds per thread.

Scalars of robot b, S[b, :]: GAMMA, DELTA, GAMMA_OLD, ALPHA_OLD (0 before the first
iteration), ALPHA_NEW, RR (r.r, being summed), BB (b.b), RR_LAST (r.r at the last test).
Integers F: F[b] = 1 once robot b converged,
F[B] = robots still running (counted by robot_step), F[B+1] = iterations done, F[B+2] = robots
running at the test before. An iteration after which every robot has converged changes nothing
and is not counted, so a loop body may hold several iterations between two tests of its condition.
"""

import functools

import warp as wp

from warpsoft.kernels import kernel
from warpsoft.kernels.corotated import fem_kernels

GAMMA, DELTA, GAMMA_OLD, ALPHA_OLD, ALPHA_NEW, RR, BB, RR_LAST = range(8)
NUM_SCALARS = 8

# where the preconditioner's input R^T r goes (see warpsoft.solvers.preconditioners)
LAYOUT_NONE = 0         # block Jacobi: u = D^{-1} r is read on the fly, no product
LAYOUT_INTERLEAVED = 1  # gemv / packed: DOF-major, the RB robots of a group interleaved (flat scalars)
LAYOUT_NODES = 2        # gemm: one vec3 per node, robot-major (a B x n matrix)

MATVEC_ROWS = "rows"      # cg_matvec: one thread per node
MATVEC_BLOCKS = "blocks"  # cg_matvec_blocks: one thread per nonzero block
MATVEC_UPPER = "upper"    # cg_matvec_blocks too: one thread per block on or above the diagonal (A = A^T)
MATVECS = (MATVEC_ROWS, MATVEC_BLOCKS, MATVEC_UPPER)


@functools.lru_cache(maxsize=None)
def robot_step_func(scalar):
    """robot_step(b, S, F, tol_sq, B): robot b's convergence test (r.r <= tol^2 b.b) and the
    roll-over of its scalars (r.r kept in RR_LAST, RR zeroed for the next sum), run by one thread
    per robot between cg_update and cg_matvec."""

    @wp.func
    def robot_step(b: int, S: wp.array2d(dtype=scalar), F: wp.array(dtype=wp.int32), tol_sq: scalar, B: int):
        if F[b] == 0:
            if S[b, RR] <= tol_sq * S[b, BB]:
                F[b] = 1
            else:
                wp.atomic_add(F, B, 1)
        S[b, RR_LAST] = S[b, RR]
        S[b, RR] = scalar(0.0)
        S[b, ALPHA_OLD] = S[b, ALPHA_NEW]
        S[b, GAMMA_OLD] = S[b, GAMMA]
        S[b, GAMMA] = scalar(0.0)
        S[b, DELTA] = scalar(0.0)

    return robot_step


@functools.lru_cache(maxsize=None)
def group_robot_step_func(scalar, robots_per_group):
    """group_robot_step(g, S, F, tol_sq, B): robot_step for the robots of group g (robots
    g RB .. g RB + RB - 1 that exist), taken by one thread of a dense product's kernel."""
    RB = int(robots_per_group)
    robot_step = robot_step_func(scalar)

    @wp.func
    def group_robot_step(g: int, S: wp.array2d(dtype=scalar), F: wp.array(dtype=wp.int32), tol_sq: scalar, B: int):
        for q in range(RB):
            if g * RB + q < B:
                robot_step(g * RB + q, S, F, tol_sq, B)

    return group_robot_step


@wp.func
def thread_item(item_robot: wp.array(dtype=wp.int32), blk: int, lane: int, num_items: int):
    """(the thread's item p (node or nonzero) in launch dims (blocks, block_dim), its robot b (the
    last item's past the end), whether the thread block's items all lie in one robot)."""
    bd = wp.block_dim()
    p = blk * bd + lane
    last = num_items - 1
    uniform = item_robot[wp.min(blk * bd, last)] == item_robot[wp.min(blk * bd + bd - 1, last)]
    return p, item_robot[wp.min(p, last)], uniform


@functools.lru_cache(maxsize=None)
def robot_add_func(scalar):
    """robot_add(S, b, col, uniform, v, lane): S[b, col] += v over the threads of a block, one
    atomic per block when the block lies in one robot (uniform, from thread_item), one per thread
    otherwise; every thread of the block must call it (v = 0 where it has nothing to add)."""

    @wp.func
    def robot_add(S: wp.array2d(dtype=scalar), b: int, col: int, uniform: bool, v: scalar, lane: int):
        if uniform:
            t = wp.tile_sum(wp.tile(v))
            if lane == 0:
                wp.atomic_add(S, b, col, t[0])
        else:
            wp.atomic_add(S, b, col, v)

    return robot_add


@functools.lru_cache(maxsize=None)
def cg_kernels(scalar, layout, robots_per_group, matvec=MATVEC_ROWS, two_terms=False):
    """The fused CG kernels for state type `scalar`, the preconditioner input `layout`,
    (LAYOUT_INTERLEAVED) `robots_per_group` robots interleaved per group, the `matvec` form and
    whether the preconditioned residual has `two_terms` (u = PA Y + PB YB)."""
    zero_w = matvec in (MATVEC_BLOCKS, MATVEC_UPPER)  # w is summed by atomics: zeroed where it was last read
    fk = fem_kernels(scalar)
    vec3, mat33 = fk["vec3"], fk["mat33"]
    RB = int(robots_per_group)
    robot_step = robot_step_func(scalar)

    robot_add = robot_add_func(scalar)

    @wp.func
    def precond_at(i: int, PA: wp.array(dtype=mat33), Y: wp.array(dtype=vec3), PB: wp.array(dtype=mat33),
                   YB: wp.array(dtype=vec3)):
        # the preconditioned residual u_i
        u = PA[i] * Y[i]
        if wp.static(two_terms):
            u = u + PB[i] * YB[i]
        return u

    @wp.func
    def loop_test(F: wp.array(dtype=wp.int32), cond: wp.array(dtype=wp.int32), max_iterations: int,
                  num_robots: int):
        # one thread, after an iteration: count it (if a robot was running before it) and set the
        # loop condition (robots still running and iterations left)
        it = F[num_robots + 1]
        if F[num_robots + 2] > 0:
            it = wp.min(it + 1, max_iterations)
        F[num_robots + 1] = it
        running = F[num_robots]
        F[num_robots + 2] = running
        F[num_robots] = 0
        cond[0] = wp.where(running > 0 and it < max_iterations, 1, 0)

    @wp.func
    def write_input(p: int, R: mat33, r: vec3, nodes_per_robot: int, groups: int,
                    inp_flat: wp.array(dtype=scalar), inp_nodes: wp.array(dtype=vec3)):
        # the preconditioner's input R^T r of node p, in its layout (one scalar store per component:
        # threads of other robots write the other components of an interleaved entry)
        if wp.static(layout == LAYOUT_INTERLEAVED):
            y = wp.transpose(R) * r
            b = p // nodes_per_robot
            a = p - b * nodes_per_robot
            g = b // RB
            k = b - g * RB
            for c in range(3):
                inp_flat[((3 * a + c) * groups + g) * RB + k] = y[c]
        if wp.static(layout == LAYOUT_NODES):
            inp_nodes[p] = wp.transpose(R) * r

    @kernel()
    def cg_reset(S: wp.array2d(dtype=scalar), F: wp.array(dtype=wp.int32), num_robots: int):
        # one thread per robot: zero its scalars and flag, and the counters
        b = wp.tid()
        for c in range(NUM_SCALARS):
            S[b, c] = scalar(0.0)
        F[b] = 0
        if b == 0:
            for c in range(3):
                F[num_robots + c] = 0

    @kernel()
    def cg_init(offsets: wp.array(dtype=wp.int32), columns: wp.array(dtype=wp.int32), values: wp.array(dtype=mat33),
                rhs: wp.array(dtype=vec3), x: wp.array(dtype=vec3), PA: wp.array(dtype=mat33),
                r: wp.array(dtype=vec3), y: wp.array(dtype=vec3), w: wp.array(dtype=vec3),
                node_robot: wp.array(dtype=wp.int32), S: wp.array2d(dtype=scalar), nodes_per_robot: int,
                groups: int, num_nodes: int, inp_flat: wp.array(dtype=scalar), inp_nodes: wp.array(dtype=vec3)):
        # r = b - A x, b.b, r.r and the preconditioner's first input (one thread per node)
        blk, lane = wp.tid()
        p, b, uniform = thread_item(node_robot, blk, lane, num_nodes)
        bb = scalar(0.0)
        rr = scalar(0.0)
        if p < num_nodes:
            acc = rhs[p]
            for k in range(offsets[p], offsets[p + 1]):
                acc = acc - values[k] * x[columns[k]]
            r[p] = acc
            bb = wp.dot(rhs[p], rhs[p])
            rr = wp.dot(acc, acc)
            if wp.static(layout == LAYOUT_INTERLEAVED):
                y[p] = vec3()
            if wp.static(zero_w):
                w[p] = vec3()
            write_input(p, PA[p], acc, nodes_per_robot, groups, inp_flat, inp_nodes)
        robot_add(S, b, BB, uniform, bb, lane)
        robot_add(S, b, RR, uniform, rr, lane)

    @kernel()
    def cg_update(PA: wp.array(dtype=mat33), Y: wp.array(dtype=vec3), PB: wp.array(dtype=mat33),
                  YB: wp.array(dtype=vec3), w: wp.array(dtype=vec3),
                  x: wp.array(dtype=vec3), r: wp.array(dtype=vec3), pv: wp.array(dtype=vec3),
                  sv: wp.array(dtype=vec3), y: wp.array(dtype=vec3), node_robot: wp.array(dtype=wp.int32),
                  robot_start: wp.array(dtype=wp.int32), S: wp.array2d(dtype=scalar),
                  F: wp.array(dtype=wp.int32), max_iterations: int, num_robots: int, nodes_per_robot: int,
                  groups: int, num_nodes: int, inp_flat: wp.array(dtype=scalar), inp_nodes: wp.array(dtype=vec3)):
        # the recurrences of one iteration (one thread per node; a converged robot, or any robot once
        # max_iterations are done, stays as it is)
        blk, lane = wp.tid()
        p, b, uniform = thread_item(node_robot, blk, lane, num_nodes)
        rr = scalar(0.0)
        if p < num_nodes:
            u = precond_at(p, PA, Y, PB, YB)
            rp = r[p]
            wk = w[p]
            if wp.static(zero_w):
                w[p] = vec3()
            if F[b] == 0 and F[num_robots + 1] < max_iterations:
                g = S[b, GAMMA]
                d = S[b, DELTA]
                ao = S[b, ALPHA_OLD]
                alpha = g / d
                pn = u
                sn = wk
                if ao != scalar(0.0):
                    beta = g / S[b, GAMMA_OLD]
                    alpha = g / (d - beta * g / ao)
                    pn = u + beta * pv[p]
                    sn = sn + beta * sv[p]
                pv[p] = pn
                sv[p] = sn
                x[p] = x[p] + alpha * pn
                rp = rp - alpha * sn
                r[p] = rp
                if p == robot_start[b]:
                    S[b, ALPHA_NEW] = alpha
            rr = wp.dot(rp, rp)
            if wp.static(layout == LAYOUT_INTERLEAVED):
                y[p] = vec3()  # the product accumulates into y
            write_input(p, PA[p], rp, nodes_per_robot, groups, inp_flat, inp_nodes)
        robot_add(S, b, RR, uniform, rr, lane)

    @kernel()
    def cg_robot_step(S: wp.array2d(dtype=scalar), F: wp.array(dtype=wp.int32), tol_sq: scalar, num_robots: int):
        # robot_step for preconditioners whose product does not take it (one thread per robot)
        robot_step(wp.tid(), S, F, tol_sq, num_robots)

    @kernel()
    def cg_matvec(offsets: wp.array(dtype=wp.int32), columns: wp.array(dtype=wp.int32),
                  values: wp.array(dtype=mat33), PA: wp.array(dtype=mat33), Y: wp.array(dtype=vec3),
                  PB: wp.array(dtype=mat33), YB: wp.array(dtype=vec3),
                  r: wp.array(dtype=vec3), w: wp.array(dtype=vec3), node_robot: wp.array(dtype=wp.int32),
                  S: wp.array2d(dtype=scalar), F: wp.array(dtype=wp.int32), cond: wp.array(dtype=wp.int32),
                  max_iterations: int,
                  num_robots: int, num_nodes: int):
        # w = A u (u = PA Y), gamma = r.u, delta = w.u; thread 0 counts the iteration (if a robot was
        # running before it) and sets the loop condition (robots still running and iterations left)
        blk, lane = wp.tid()
        p, b, uniform = thread_item(node_robot, blk, lane, num_nodes)
        ru = scalar(0.0)
        wu = scalar(0.0)
        if p < num_nodes:
            acc = vec3()
            for k in range(offsets[p], offsets[p + 1]):
                j = columns[k]
                acc = acc + values[k] * precond_at(j, PA, Y, PB, YB)
            u = precond_at(p, PA, Y, PB, YB)
            w[p] = acc
            ru = wp.dot(r[p], u)
            wu = wp.dot(acc, u)
        robot_add(S, b, GAMMA, uniform, ru, lane)
        robot_add(S, b, DELTA, uniform, wu, lane)
        if p == 0:
            loop_test(F, cond, max_iterations, num_robots)

    @kernel()
    def cg_matvec_blocks(items: wp.array(dtype=wp.int32), block_row: wp.array(dtype=wp.int32),
                         columns: wp.array(dtype=wp.int32), values: wp.array(dtype=mat33), PA: wp.array(dtype=mat33),
                         Y: wp.array(dtype=vec3), PB: wp.array(dtype=mat33), YB: wp.array(dtype=vec3),
                         r: wp.array(dtype=vec3), w: wp.array(dtype=vec3), item_robot: wp.array(dtype=wp.int32),
                         S: wp.array2d(dtype=scalar), F: wp.array(dtype=wp.int32), cond: wp.array(dtype=wp.int32),
                         max_iterations: int, num_robots: int, num_items: int):
        # cg_matvec with one thread per block k = (i, j): w_i += A_k u_j (w zeroed by cg_update),
        # delta += u_i . A_k u_j, and the diagonal block's thread adds gamma's r_i . u_i. MATVEC_BLOCKS:
        # every nonzero block, k = q (items unread). MATVEC_UPPER: k = items[q], the blocks with j >= i
        # of a symmetric A, each off the diagonal also adding w_j += A_k^T u_i and counting twice in
        # delta (u_j . A_k^T u_i is the same number)
        blk, lane = wp.tid()
        q, b, uniform = thread_item(item_robot, blk, lane, num_items)
        ru = scalar(0.0)
        wu = scalar(0.0)
        if q < num_items:
            k = q
            if wp.static(matvec == MATVEC_UPPER):
                k = items[q]
            i = block_row[k]
            j = columns[k]
            Ak = values[k]
            t = Ak * precond_at(j, PA, Y, PB, YB)
            wp.atomic_add(w, i, t)
            u = precond_at(i, PA, Y, PB, YB)
            wu = wp.dot(u, t)
            if i == j:
                ru = wp.dot(r[i], u)
            elif wp.static(matvec == MATVEC_UPPER):
                wp.atomic_add(w, j, wp.transpose(Ak) * u)
                wu = scalar(2.0) * wu
        robot_add(S, b, GAMMA, uniform, ru, lane)
        robot_add(S, b, DELTA, uniform, wu, lane)
        if q == 0:
            loop_test(F, cond, max_iterations, num_robots)

    @kernel()
    def cg_count(F: wp.array(dtype=wp.int32), num_robots: int, counts: wp.array(dtype=wp.int64)):
        # after a solve (one thread per robot): counts[0] += iterations, counts[1] += robots not converged
        b = wp.tid()
        if b == 0:
            counts[0] = counts[0] + wp.int64(F[num_robots + 1])
        if F[b] == 0:
            wp.atomic_add(counts, 1, wp.int64(1))

    return dict(cg_reset=cg_reset, cg_init=cg_init, cg_update=cg_update, cg_robot_step=cg_robot_step,
                cg_matvec=cg_matvec, cg_matvec_blocks=cg_matvec_blocks, cg_count=cg_count)
