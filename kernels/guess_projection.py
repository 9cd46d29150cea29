"""Warp kernels of the projected initial guess (warpsoft.solvers.initial_guess.ProjectionGuess).

The step's solution x_n = dv of A_n x = b_n changes smoothly from step to step, and so its
earlier solutions span most of it. With D = [d_0 ... d_{k-1}] the backward differences of the
last k solutions (d_0 = x_{n-1}, d_1 = x_{n-1} - x_{n-2}, ...; the span of the solutions
themselves, far better conditioned), the guess is the Galerkin projection on that span in
the current matrix (Fischer 1998, "Projection techniques for iterative solution of Ax = b
with successive right-hand sides"):

    x_0 = D c,   (D^T A_n D) c = D^T b_n,

the element of span(D) nearest to the solution in the A_n-norm. The k x k system is solved
by a Cholesky factorisation that drops the columns whose pivot falls below `drop` times its
diagonal entry (directions the others already span, to rounding), per robot of a batch.

Kernels, in the order a step launches them: `projection_gram` (one thread per node: A D and
the sums of D^T A D and D^T b, per thread block first), `projection_solve` (one thread per
robot), `projection_combine` (one thread per node: x_0 = D c; zeroes the sums for the next
step) and, after the step's first solve, `record_solution` (one thread per node: the new
differences). The number of valid differences is min(step[1], k), step[1] the solutions
recorded since the solver's reset_history (kernels/corotated.py advance_step).
"""

import functools

import warp as wp

from warpsoft.kernels import kernel
from warpsoft.kernels.conjugate_gradient import robot_add_func, thread_item
from warpsoft.kernels.corotated import fem_kernels


@functools.lru_cache(maxsize=None)
def projection_kernels(scalar, history):
    """The kernels for state type `scalar` and `history` (k) differences kept."""
    K = int(history)
    fk = fem_kernels(scalar)
    vec3 = fk["vec3"]
    vecK3 = wp.types.vector(3 * K, wp.float64)  # the K vectors (A D)_i of one node, flattened, in float64
    NS = K * (K + 1) // 2 + K  # sums per robot: the upper triangle of D^T A D, then D^T b
    sum_add = robot_add_func(wp.float64)  # per block first where the block lies in one robot

    @wp.func
    def sum_index(c: int, d: int):
        # position of (c, d), c <= d, in the row-major upper triangle
        return c * K - c * (c - 1) // 2 + (d - c)

    @kernel()
    def record_solution(x: wp.array(dtype=vec3), D: wp.array2d(dtype=vec3)):
        # one thread per node: D <- the backward differences with x as the newest solution
        i = wp.tid()
        old = D[0, i]
        new = x[i]
        D[0, i] = new
        for j in range(1, K):
            older = D[j, i]
            new = new - old
            D[j, i] = new
            old = older

    @kernel(module_options={"max_unroll": max(16, NS)})
    def projection_gram(offsets: wp.array(dtype=wp.int32), columns: wp.array(dtype=wp.int32),
                        values: wp.array(dtype=fk["mat33"]), D: wp.array2d(dtype=vec3), b: wp.array(dtype=vec3),
                        node_robot: wp.array(dtype=wp.int32), step: wp.array(dtype=wp.int32), num_nodes: int,
                        sums: wp.array2d(dtype=wp.float64)):
        # one thread per node p: (A d_c)_p for the valid columns c, then the node's share of
        # d_c . A d_e (c <= e) and d_c . b, summed over the thread block (one atomic per sum) when
        # the block lies in one robot, else per thread (kernels/conjugate_gradient.py robot_add). All in float64
        # whatever the state's type: A d of smooth d cancels, and float32 products would cost the
        # small system its digits
        blk, lane = wp.tid()
        p, r, uniform = thread_item(node_robot, blk, lane, num_nodes)
        valid = wp.min(step[1], K)
        ad = vecK3()
        if p < num_nodes:
            for k in range(offsets[p], offsets[p + 1]):
                a = wp.mat33d(values[k])
                j = columns[k]
                for c in range(K):
                    if c < valid:
                        v = a * wp.vec3d(D[c, j])
                        ad[3 * c + 0] = ad[3 * c + 0] + v[0]
                        ad[3 * c + 1] = ad[3 * c + 1] + v[1]
                        ad[3 * c + 2] = ad[3 * c + 2] + v[2]
        for c in range(K):
            dc = wp.vec3d()
            if p < num_nodes and c < valid:
                dc = wp.vec3d(D[c, p])
            for e in range(c, K):
                s = dc[0] * ad[3 * e + 0] + dc[1] * ad[3 * e + 1] + dc[2] * ad[3 * e + 2]
                sum_add(sums, r, sum_index(c, e), uniform, s, lane)
            sb = wp.float64(0.0)
            if p < num_nodes:
                sb = wp.dot(dc, wp.vec3d(b[p]))
            sum_add(sums, r, K * (K + 1) // 2 + c, uniform, sb, lane)

    @kernel()
    def projection_solve(sums: wp.array2d(dtype=wp.float64), step: wp.array(dtype=wp.int32), drop: wp.float64,
                         L: wp.array3d(dtype=wp.float64), coef: wp.array2d(dtype=wp.float64)):
        # one thread per robot r: coef = (D^T A D)^{-1} D^T b over the kept columns (Cholesky
        # G = L L^T, a column dropped where its pivot is below drop times its diagonal entry)
        r = wp.tid()
        valid = wp.min(step[1], K)
        for j in range(K):
            coef[r, j] = wp.float64(0.0)
        for j in range(valid):
            gjj = sums[r, sum_index(j, j)]
            piv = gjj
            for m in range(j):
                piv = piv - L[r, j, m] * L[r, j, m]
            L[r, j, j] = wp.float64(0.0)
            if gjj > wp.float64(0.0) and piv > drop * gjj:
                ljj = wp.sqrt(piv)
                L[r, j, j] = ljj
                for i in range(j + 1, valid):
                    lij = sums[r, sum_index(j, i)]
                    for m in range(j):
                        lij = lij - L[r, i, m] * L[r, j, m]
                    L[r, i, j] = lij / ljj
            else:
                for i in range(j + 1, valid):
                    L[r, i, j] = wp.float64(0.0)
        # L y = D^T b (y kept in coef), then L^T c = y
        for j in range(valid):
            if L[r, j, j] > wp.float64(0.0):
                y = sums[r, K * (K + 1) // 2 + j]
                for m in range(j):
                    y = y - L[r, j, m] * coef[r, m]
                coef[r, j] = y / L[r, j, j]
        for jj in range(valid):
            j = valid - 1 - jj
            if L[r, j, j] > wp.float64(0.0):
                c = coef[r, j]
                for m in range(j + 1, valid):
                    c = c - L[r, m, j] * coef[r, m]
                coef[r, j] = c / L[r, j, j]

    @kernel()
    def projection_combine(D: wp.array2d(dtype=vec3), coef: wp.array2d(dtype=wp.float64),
                           node_robot: wp.array(dtype=wp.int32), robot_start: wp.array(dtype=wp.int32),
                           step: wp.array(dtype=wp.int32), x: wp.array(dtype=vec3),
                           sums: wp.array2d(dtype=wp.float64)):
        # one thread per node: x_0 = D c (zero before any solution); the robot's first node
        # zeroes its sums for the next step's projection_gram
        i = wp.tid()
        r = node_robot[i]
        valid = wp.min(step[1], K)
        g = wp.vec3d()
        for c in range(K):
            if c < valid:
                g = g + coef[r, c] * wp.vec3d(D[c, i])
        x[i] = vec3(g)
        if i == robot_start[r]:
            for q in range(NS):
                sums[r, q] = wp.float64(0.0)

    return dict(record_solution=record_solution, projection_gram=projection_gram, projection_solve=projection_solve,
                projection_combine=projection_combine, num_sums=NS)
