"""Preconditioners of the implicit step's CG solve on a Warp device (`linear_solver="warp-cg"`).

The step matrix of a soft robot, A = (1 + h a) M + (h b + h^2) K(q), is stiffness-dominated:
Jacobi-preconditioned CG needs about 1100-1300 iterations at a relative tolerance of 1e-6 on
the SoftRobots trunk at h = 0.01 s. A factorisation of one step's matrix is a poor
preconditioner a few steps later, because the stiff element modes turn with the elements
(measured: 300-800 iterations). What A does change by is the rotation of its elements,
K(q) = sum_e R_e K_e R_e^T, so the preconditioner here undoes the rotation first:

    "rotated-rest-inverse":  z = R A_0^{-1} R^T r,

A_0 the step matrix at the rest shape (R_e = I), inverted densely once on the host, R the
block-diagonal of one rotation per node (the polar factor of the volume-weighted sum of the
rotations of the node's tetrahedra, refreshed on the device each step). Measured on the
709-node trunk bent by 2 N on one cable (nodal rotations up to 158 degrees): 18-89
iterations, against 1100-1300 for Jacobi. Its cost is one dense product per iteration
(n^2 stored values for n DOFs per robot, float32 by default), so it is chosen for robots of up to
`dense_max_dofs` DOFs; the robots of a batch with the same mesh share one A_0^{-1}
(computed from the first robot's material: for the others it is still a preconditioner).

    "block-jacobi": z = D^{-1} r with D the 3x3 diagonal blocks of A (any size).

    "rotated-two-level": z = D^{-1} r + R V Lambda^{-1} V^T R^T r, block Jacobi plus a coarse
    correction on the k softest modes of A_0 (A_0 V = V Lambda), turned like the rest inverse:
    4 n k flops per iteration instead of the dense inverse's 2 n^2, for 2-4 times its iterations
    (scripts/bench_preconditioner.py), and 3.6-18 times fewer iterations than block Jacobi on the
    20k- and 100k-tet trunks (scripts/bench_two_level.py): meant for robots above the dense
    inverse's size, where block Jacobi's iterations dominate.

Each object exposes `operator` (a warp.optim.linear.LinearOperator for CG's `M`),
`update()`, launched after every assembly, and what the fused CG (warpsoft.fused_cg) needs:
`fused_layout` (where its input R^T r goes, kernels/cg.py), `fused_PA`/`fused_Y` and
`fused_PB`/`fused_YB` (u_i = PA_i Y_i + PB_i YB_i is the preconditioned residual at node i; a
Y of None is the CG's own residual, a PB of None no second term), `fused_buffers()` (the
product's input and output arrays) and `fused_product(S, F, tol_sq)`. None of them
synchronises with the host, so all can be captured in a CUDA graph.
"""
from __future__ import annotations

import inspect
import logging

import numpy as np
import scipy.linalg as sla
import scipy.sparse.linalg as spla
import warp as wp
import warp.optim.linear as wla

from kernels.cg import LAYOUT_INTERLEAVED, LAYOUT_NODES, LAYOUT_NONE, NUM_SCALARS
from kernels.precond import (cast_copy, gather_columns_kernel, grouped_gemm_kernel, grouped_problems,
                             invert_diagonal_blocks, packed_symmetric_kernel, precond_kernels, row_dot_kernel,
                             tile_gemm_kernel)

from .blas import RowsTimesMatrix
from .errors import ModelError

log = logging.getLogger("warpsoft")

PRECONDITIONERS = ("auto", "block-jacobi", "rotated-rest-inverse", "rotated-two-level")
DENSE_PRODUCTS = ("auto", "gemv", "packed", "gemm", "hodlr", "blas")
# the dense products that take the robots' rotated residuals as the rows of a B x n matrix (gemm_rows),
# in the inverse's storage type, and write t2 the same way
ROW_PRODUCTS = ("gemm", "hodlr", "blas")


class BlockJacobi:
    """z = D^{-1} r, D the 3x3 diagonal blocks of the step matrix (refreshed by `update`)."""

    name = "block-jacobi"
    fused_layout = LAYOUT_NONE
    fused_PB = fused_YB = None

    def __init__(self, solver):
        m = solver.model
        self.model = m
        self.diag = wp.array(m.diagonal_blocks_np.astype(np.int32), dtype=wp.int32, device=m.device)
        self.inv = wp.zeros(m.num_nodes, dtype=m.mat33, device=m.device)
        self.kernels = precond_kernels(m.scalar, m.scalar, 1)
        n3 = 3 * m.num_nodes
        self.operator = wla.LinearOperator((n3, n3), m.mat33, m.device, self._matvec)
        self.fused_PA, self.fused_Y = self.inv, None  # u = D^{-1} r (Y: the fused CG's own residual)

    def fused_buffers(self):
        """No product, no buffers."""
        return {}

    def fused_product(self, S, F, tol_sq):
        """Nothing to launch: u = D^{-1} r is read on the fly by the fused CG (False: it takes
        the robot step itself)."""
        return False

    def update(self):
        m = self.model
        wp.launch(invert_diagonal_blocks, m.num_nodes, inputs=[m.A.values, self.diag, self.inv], device=m.device)

    def _matvec(self, x, y, z, alpha, beta):
        m = self.model
        wp.launch(self.kernels["rotate_axpby"], m.num_nodes, device=m.device,
                  inputs=[self.inv, x, y, m.scalar(alpha), m.scalar(beta), z])


def _same_mesh_blocks(model, blocks, name):
    """(robots, nodes per robot) of a batch whose robots share one mesh (`blocks` when the caller
    has checked already), or a ModelError naming preconditioner `name`."""
    blocks = _robot_blocks(model) if blocks is None else blocks
    if blocks is None:
        raise ModelError(f"the {name} preconditioner needs every robot of a batch to have the same "
                         "mesh and fixed nodes; use preconditioner='block-jacobi' for mixed batches")
    return blocks


def rest_matrix(solver, h, robot_nodes):
    """A_0 of the first robot: the step matrix at step h [s] assembled at the rest shape, on the
    host (scipy BSR; only the first robot's blocks travel: a batch is block-diagonal)."""
    m = solver.model
    zero_v = wp.zeros(m.num_nodes, dtype=m.vec3, device=m.device)
    tens = wp.zeros(max(m.num_cables, 1), dtype=m.scalar, device=m.device)
    solver.assemble(m.X, zero_v, m.X, tens, h, first=True)
    return solver._scipy_matrix(block_rows=robot_nodes)


class NodalRotations:
    """R_i, one rotation per node: the polar factor of the volume-weighted sum of the rotations of
    the tetrahedra around node i (the element rotations of the solver's last assembly, solver.rot)."""

    def __init__(self, solver):
        m = self.model = solver.model
        N, dev = m.num_nodes, m.device
        self.kernels = precond_kernels(m.scalar, m.scalar, 1)
        self.acc = wp.zeros(N, dtype=m.mat33, device=dev)
        self.R = wp.zeros(N, dtype=m.mat33, device=dev)
        self.R.assign(np.tile(np.eye(3), (N, 1, 1)).astype(m.np_dtype))
        self.rot = solver.rot
        # volume weights of order one (raw volumes ~1e-9 m^3 underflow the polar factor's tests in float32)
        vol = m.vol.numpy().astype(np.float64)
        self.weights = wp.array((vol / vol.mean()).astype(m.np_dtype), dtype=m.scalar, device=dev)

    def update(self):
        m, k = self.model, self.kernels
        self.acc.zero_()
        wp.launch(k["accumulate_rotations"], m.num_tets, device=m.device, inputs=[m.tets, self.weights, self.rot, self.acc])
        wp.launch(k["nodal_rotations"], m.num_nodes, device=m.device, inputs=[self.acc, m.polar_iterations, self.R])


def _robot_blocks(model):
    """(number of robots, nodes per robot) if every robot of the (batched) model has the same
    mesh, fixed nodes and rest shape matrices; else None."""
    offs = model.batch_dof_offsets
    if offs is None:
        return 1, model.num_nodes
    sizes = np.diff(offs) // 3
    tet_offs = model.batch_tet_offsets
    if np.any(sizes != sizes[0]) or np.any(np.diff(tet_offs) != tet_offs[1] - tet_offs[0]):
        return None
    B, n, T = len(sizes), int(sizes[0]), int(tet_offs[1] - tet_offs[0])
    tets = model.tets.numpy().reshape(B, T, 4) - (np.arange(B) * n)[:, None, None]
    Bm = model.Bm.numpy().reshape(B, T, 9)
    fixed = model.fixed.numpy().reshape(B, n)
    same = (np.all(tets == tets[0]) and np.all(fixed == fixed[0])
            and np.allclose(Bm, Bm[0], rtol=1e-9, atol=0.0))
    return (B, n) if same else None


class RotatedRestInverse:
    """z = R A_0^{-1} R^T r (see the module docstring), for a step of h seconds.

    Args:
        solver: the ImplicitEuler whose model and buffers it uses.
        h: the time step [s] A_0 is built for.
        storage: scalar type of the stored dense inverse, "float32" (default: half the bytes
            per CG iteration; a preconditioner needs no more) or "float64".
        robots_per_thread: robots of a batch sharing each load of A_0^{-1} in one thread
            (default: all of them up to 8).
        blocks: (robots, nodes per robot) when the caller has checked the batch already.
        product: how the dense product runs: "gemv" (a thread per column chunk, robot group
            and DOF; one load of A_0^{-1} serves `robots_per_thread` robots), "packed" (only
            the upper-triangle blocks of the symmetric A_0^{-1} are stored, `packed_block`
            square, and each is read once for both of its products: half the bytes), "gemm" (a tiled
            matrix-matrix product P [x_1 ... x_B], one load of a tile serving `tile[1]` robots
            from shared memory, in the storage type: where it is not the state's, the robots' rows
            are converted to it and back around the product, two launches), "hodlr" (the same
            layout and conversions, over A_0^{-1}'s HODLR form: `hodlr_levels`, `hodlr_tol` below;
            not taken by "auto" until measured on a GPU), "blas" (the same layout and conversions, the
            product a library GEMM: cuBLAS on CUDA (by ctypes, or through CuPy or PyTorch), numpy's BLAS on the CPU,
            warpsoft.blas; not taken by "auto" until measured on a GPU) or "auto" (gemm for
            batches of at least `gemm_min_robots` robots, in either storage type, packed for one
            robot, gemv otherwise: the fastest of each case on an H100, BENCHMARKS.md; for a
            1024-robot float64 batch gemm with the float64 inverse beat gemv by 1.41x in session
            4, and gemm with the float32 inverse beat it in float64 by 1.12x in session 7).
        tile: (robots, DOFs, inner) of one thread block's tile in the gemm product
            [R^T x_1 ... R^T x_B]^T A_0^{-1} (A_0^{-1} is symmetric), and of the hodlr product's
            grouped products (its pieces padded to multiples of the DOFs and inner sizes).
        packed_block: the block size of the packed product (its threads per block).
        packed_stage_x: the packed product also stages its two x segments in shared memory and
            unrolls its loops (kernels/precond.py packed_symmetric_kernel stage_x).
        packed_blocks_per_group: stored blocks per thread block of the packed product (its
            blocks_per_group; above 1 its x is read from global memory, whatever packed_stage_x).
        gemm_min_robots: the smallest batch "auto" gives the gemm product.
        hodlr_levels, hodlr_tol: product="hodlr": A_0^{-1} in HODLR form (warpsoft.hodlr:
            `hodlr_levels` bisections of the DOFs, off-diagonal blocks truncated at `hodlr_tol`
            times its norm), its pieces multiplied over the robots by grouped tile products with
            the gemm product's tile and threads (each piece padded to multiples of the tile). On
            the 709- and 1577-node trunks 3 levels at 1e-7 take 23 and 21 % of the dense
            product's multiply-adds (38 and 29 % with the 64-wide tiles' padding) for the same CG
            iterations (scripts/study_hodlr.py; a 4-robot batch of the 709-node trunk on this CPU
            took the same iterations, +-1, as the gemm product); 1e-5 already costs 6-16 times the
            iterations at four levels. The DOFs are taken in the mesh's numbering or, where that gives the
            cheaper form, in the order of their nodes along the rest shape's principal axis
            (warpsoft.hodlr.axis_order; the robots' rows are then permuted into it and back around
            the product, two launches). Not yet measured on a GPU.
        hodlr_max_k_tiles: product="hodlr": the most inner tiles one thread block of a grouped
            product sums; a piece with more is split into near-equal parts whose partial tiles
            add by atomics (kernels/precond.py grouped_problems). The restriction to a level's
            rank (X_c V) is a tall, skinny product: without the split the first level of a
            1024-robot batch of the 709-node trunk is 32 thread blocks each chaining 34 tile
            loads, a serial chain as long as half the dense product's on a quarter of the GPU's
            multiprocessors; 8 (default) gives it 160 blocks of at most 7. A choice from the
            launch shapes, not yet measured on a GPU; 0 or None: no split.
        gemm_split_k: thread blocks per tile of the gemm product's output, each taking a
            contiguous part of the inner dimension and adding its partial tile by atomics
            (kernels/precond.py tile_gemm_kernel split_k): more blocks in flight for the same flops.
            1 (default): 4 was slower for a 1024-robot batch on an H100 (BENCHMARKS.md, session 7).
        block_dim: threads per block of the gemm product.
        blas_backend: product="blas": warpsoft.blas.BLAS_BACKENDS ("auto": numpy on the CPU; on
            CUDA cublas where libcublas loads, else CuPy if it imports, else PyTorch).
    """

    name = "rotated-rest-inverse"
    fused_PB = fused_YB = None

    def __init__(self, solver, h, *, storage="float32", robots_per_thread=None, blocks=None, product="auto",
                 tile=(64, 64, 32), gemm_min_robots=64, block_dim=128, packed_block=32, packed_stage_x=False,
                 packed_blocks_per_group=1, gemm_split_k=1, hodlr_levels=3, hodlr_tol=1e-7,
                 hodlr_max_k_tiles=8, blas_backend="auto"):
        m = self.model = solver.model
        self.num_robots, self.robot_nodes = _same_mesh_blocks(m, blocks, self.name)
        n = 3 * self.robot_nodes
        if storage not in ("float32", "float64"):
            raise ModelError(f"preconditioner storage must be 'float32' or 'float64'; got {storage!r}")
        pscalar = wp.float32 if storage == "float32" else wp.float64
        if product not in DENSE_PRODUCTS:
            raise ModelError(f"dense product must be one of {DENSE_PRODUCTS}; got {product!r}")
        same_type = pscalar == m.scalar
        if product == "auto":
            if self.num_robots >= int(gemm_min_robots):
                product = "gemm"
            else:
                product = "packed" if self.num_robots == 1 else "gemv"
        self.product = product
        self.h = float(h)
        self.storage = storage
        RB = min(self.num_robots, 8) if robots_per_thread is None else int(robots_per_thread)
        self.robots_per_thread = RB
        self.kernels = precond_kernels(m.scalar, pscalar, RB)
        self.groups = (self.num_robots + RB - 1) // RB
        # columns per thread: enough threads (~2^18) to cover the card's latency, few atomics
        self.chunk = int(max(32, min(1024, -(-n * n * self.groups // (1 << 18)))))
        self.chunks = -(-n // self.chunk)
        A0inv = self.dense_inverse(rest_matrix(solver, self.h, self.robot_nodes).toarray()).astype(np.dtype(storage))
        if product == "packed":
            T = self.packed_block = int(packed_block)
            nb = -(-n // T)
            I, J = np.triu_indices(nb)
            padded = np.zeros((nb * T, nb * T), dtype=A0inv.dtype)
            padded[:n, :n] = A0inv
            blocks = padded.reshape(nb, T, nb, T).transpose(0, 2, 1, 3)[I, J]  # (blocks, T, T)
            self.P = wp.array(blocks.reshape(-1, T), dtype=pscalar, device=m.device)
            self.block_row = wp.array(I.astype(np.int32), dtype=wp.int32, device=m.device)
            self.block_col = wp.array(J.astype(np.int32), dtype=wp.int32, device=m.device)
            self.packed_group = int(packed_blocks_per_group)
            if self.packed_group < 1:
                raise ModelError(f"packed_blocks_per_group must be >= 1; got {packed_blocks_per_group}")
            self.packed_stage_x = bool(packed_stage_x) and self.packed_group == 1
            self.packed = packed_symmetric_kernel(m.scalar, pscalar, RB, T, self.packed_stage_x, self.packed_group)
            rows = nb * T
        elif product == "hodlr":
            if hodlr_max_k_tiles is not None and int(hodlr_max_k_tiles) < 0:
                raise ModelError(f"hodlr_max_k_tiles must be a number of inner tiles >= 1, or 0 or None for no "
                                 f"split; got {hodlr_max_k_tiles}")
            self.hodlr_max_k_tiles = int(hodlr_max_k_tiles or 0)
            self._build_hodlr(A0inv, pscalar, tuple(int(t) for t in tile), hodlr_levels, hodlr_tol)
            rows = n
        else:
            self.P = wp.array(A0inv, dtype=pscalar, device=m.device)
            rows = n
        del A0inv
        N, dev = m.num_nodes, m.device
        self.rotations = NodalRotations(solver)
        self.R = self.rotations.R
        self.t2 = wp.zeros(N, dtype=m.vec3, device=dev)  # the product A_0^{-1} R^T r, one vec3 per node
        if product in ROW_PRODUCTS:
            # R^T r of robot b as row b of a B x n matrix (the nodes are robot-major), times A_0^{-1}
            self.tile = tuple(int(t) for t in tile)
            self.block_dim = int(block_dim)
            self.split_k = int(gemm_split_k)
            if product != "blas" and (self.split_k < 1 or self.split_k > -(-n // self.tile[2])):
                raise ModelError(f"gemm_split_k must be between 1 and the product's {-(-n // self.tile[2])} inner "
                                 f"tiles (n = {n} DOFs per robot, tile {self.tile}); got {gemm_split_k}")
            if product == "gemm":  # hodlr: its grouped kernel, from _build_hodlr
                self.gemm = tile_gemm_kernel(pscalar, *self.tile, split_k=self.split_k)
            self.gemm_in = wp.zeros(N, dtype=m.vec3, device=dev)
            self.gemm_rows = self.gemm_in.view(m.scalar).reshape((self.num_robots, n))
            self.t2_rows = self.t2.view(m.scalar).reshape((self.num_robots, n))
            # the product's input and output rows in the storage type, where it is not the state's,
            # with the flat views of both sides of each conversion
            self.gemm_cast = None
            if not same_type:
                x, y = (wp.zeros((self.num_robots, n), dtype=pscalar, device=dev) for _ in range(2))
                self.gemm_cast = (x, y, (self.gemm_rows.flatten(), x.flatten()), (y.flatten(), self.t2_rows.flatten()))
            if product == "blas":
                x, y = (self.gemm_rows, self.t2_rows) if same_type else self.gemm_cast[:2]
                self.blas = RowsTimesMatrix(x, self.P, y, backend=blas_backend)
            self.fused_layout = LAYOUT_NODES
        else:
            # R^T r, DOF-major with the robots of a group interleaved (see kernels/precond.py)
            self.t1 = wp.zeros(rows * self.groups, dtype=self.kernels["vecRB"], device=dev)
            self.t1_flat = self.t1.view(m.scalar).flatten()
            self.t1_2d = self.t1_flat.reshape((rows, self.groups * RB))  # the staged packed product's x
            self.t2_flat = self.t2.view(m.scalar).flatten()
            self.fused_layout = LAYOUT_INTERLEAVED
            self._no_cg = (wp.zeros((1, NUM_SCALARS), dtype=m.scalar, device=dev), wp.zeros(1, dtype=wp.int32, device=dev))
        self.fused_PA, self.fused_Y = self.R, self.t2
        n3 = 3 * N
        self.operator = wla.LinearOperator((n3, n3), m.mat33, dev, self._matvec)

    def _build_hodlr(self, A0inv, pscalar, tile, levels, tol):
        """The HODLR form of A0inv, for grouped products in `tile`s, and their operands on the device."""
        from math import lcm

        from .hodlr import axis_order, hodlr

        m, dev = self.model, self.model.device
        tm, tn, tk = tile
        G = lcm(tn, tk)
        nodes = axis_order(m.X.numpy()[:self.robot_nodes])
        dofs = (3 * nodes[:, None] + np.arange(3)).ravel()
        form = hodlr(A0inv, levels=levels, tol=tol, granule=G)  # in the mesh's own numbering
        form_axis = hodlr(A0inv[np.ix_(dofs, dofs)], levels=levels, tol=tol, granule=G)
        self.hodlr_order = None  # the DOF order the form is built and multiplied in (None: the mesh's)
        if form_axis.padded_multiply_adds() < form.padded_multiply_adds():
            form, self.hodlr_order = form_axis, dofs
            B, n = self.num_robots, dofs.size
            self.hodlr_perm = (wp.array(dofs.astype(np.int32), dtype=wp.int32, device=dev),
                               wp.array(np.argsort(dofs).astype(np.int32), dtype=wp.int32, device=dev),
                               wp.zeros((B, n), dtype=pscalar, device=dev), wp.zeros((B, n), dtype=pscalar, device=dev),
                               gather_columns_kernel(pscalar))
        self.hodlr_form = form
        self.hodlr_levels, self.hodlr_tol = len(form.levels), float(tol)
        leaves, levels_, t_width = form.stacked()
        i32 = lambda a: wp.array(np.asarray(a, dtype=np.int32), dtype=wp.int32, device=dev)
        arr = lambda a: wp.array(a, dtype=pscalar, device=dev)
        a_col, c_col, D = leaves
        S = D.shape[1]
        self.P = arr(D)

        def launch(src, a, c, B, rows, width, dst):
            # (input "x" or "T", its problems (a_col, b_row, k_tiles, c_col), right factors, output width, "y" or "T")
            return (src, tuple(i32(v) for v in grouped_problems(a, c, rows, tk, self.hodlr_max_k_tiles)), B, width, dst)

        self.hodlr_launches = [launch("x", a_col, c_col, self.P, S, S, "y")]
        for (ra, rc, Br, Sl, K), (pa, pc, Bp, K2, Sl2) in levels_:
            self.hodlr_launches.append(launch("x", ra, rc, arr(Br), Sl, K, "T"))
            self.hodlr_launches.append(launch("T", pa, pc, arr(Bp), K2, Sl2, "y"))
        self.hodlr_T = wp.zeros((self.num_robots, max(t_width, 1)), dtype=pscalar, device=dev)
        self.gemm = grouped_gemm_kernel(pscalar, tm, tn, tk)

    def stored_arrays(self):
        """The device arrays the product reads each CG iteration (the dense inverse, or the HODLR
        form's leaves and factors)."""
        if self.product == "hodlr":
            return [B for _, _, B, _, _ in self.hodlr_launches]
        return [self.P]

    @staticmethod
    def dense_inverse(A):
        """Inverse of a dense SPD matrix by Cholesky (LAPACK potrf/potri), symmetrised."""
        c, info = sla.lapack.dpotrf(np.asarray(A, dtype=np.float64), lower=False)
        if info != 0:
            raise ModelError(f"the rest-shape step matrix is not positive definite (Cholesky pivot {info}); "
                             "check the material and the fixed nodes")
        inv, info = sla.lapack.dpotri(c, lower=False)
        if info != 0:
            raise ModelError(f"inverting the rest-shape step matrix failed (LAPACK potri info {info})")
        return np.triu(inv) + np.triu(inv, 1).T

    def dense(self):
        """A_0^{-1} as stored (n x n numpy array, the storage type), whichever the product's layout."""
        if self.product == "hodlr":
            Q = self.hodlr_form.dense()
            if self.hodlr_order is None:
                return Q
            inverse = np.argsort(self.hodlr_order)
            return Q[np.ix_(inverse, inverse)]
        P = self.P.numpy()
        if self.product != "packed":
            return P
        T, n = self.packed_block, 3 * self.robot_nodes
        nb = -(-n // T)
        full = np.zeros((nb, nb, T, T), dtype=P.dtype)
        I, J = self.block_row.numpy(), self.block_col.numpy()
        full[I, J] = P.reshape(-1, T, T)
        full[J, I] = P.reshape(-1, T, T).transpose(0, 2, 1)
        return full.transpose(0, 2, 1, 3).reshape(nb * T, nb * T)[:n, :n]

    def update(self):
        """Nodal rotations from the element rotations of the last assembly (solver.rot)."""
        self.rotations.update()

    def fused_buffers(self):
        """The product's output t2 (zeroed by the fused CG where it accumulates) and input, for
        the fused CG's kernels (kernels/cg.py: y, inp_flat or inp_nodes, nodes_per_robot, groups and
        robots_per_group, the robots interleaved in one entry of t1)."""
        io = dict(y=self.t2, nodes_per_robot=self.robot_nodes, groups=self.groups,
                  robots_per_group=self.robots_per_thread)
        if self.product in ROW_PRODUCTS:
            return dict(io, inp_nodes=self.gemm_in)
        return dict(io, inp_flat=self.t1_flat)

    def fused_product(self, S, F, tol_sq):
        """t2 = A_0^{-1} (R^T r) from the input the fused CG wrote (t1 or gemm_in), t2 zeroed by it where
        the product accumulates. gemv and packed also take the CG's robot step (True)."""
        return self._product(S, F, tol_sq, 1)

    def _product(self, S, F, tol_sq, cg_step):
        m = self.model
        n = 3 * self.robot_nodes
        if self.product in ROW_PRODUCTS:
            tm, tn, tk = self.tile
            if self.gemm_cast is None:
                x, y = self.gemm_rows, self.t2_rows
            else:
                x, y, to_storage, to_state = self.gemm_cast
                wp.launch(cast_copy, x.size, device=m.device, inputs=list(to_storage))
            if self.product == "blas":
                self.blas()
            elif self.product == "hodlr":  # every piece adds into y (and T) by tile atomics
                xo, yo = x, y
                if self.hodlr_order is not None:  # into the form's DOF order and back
                    order, inverse, x, y, gather = self.hodlr_perm
                    wp.launch(gather, x.shape, device=m.device, inputs=[xo, order, x])
                y.zero_()
                self.hodlr_T.zero_()
                io = dict(x=x, y=y, T=self.hodlr_T)
                for src, (a_col, b_row, k_tiles, c_col), B, width, dst in self.hodlr_launches:
                    wp.launch_tiled(self.gemm, dim=[-(-self.num_robots // tm), width // tn, a_col.shape[0]],
                                    block_dim=self.block_dim, device=m.device,
                                    inputs=[io[src], a_col, B, b_row, k_tiles, io[dst], c_col])
                if self.hodlr_order is not None:
                    wp.launch(gather, y.shape, device=m.device, inputs=[y, inverse, yo])
                    y = yo
            else:
                dims = [-(-self.num_robots // tm), -(-n // tn)]
                if self.split_k > 1:  # the partial tiles are added into y
                    y.zero_()
                    dims.append(self.split_k)
                wp.launch_tiled(self.gemm, dim=dims, block_dim=self.block_dim,
                                device=m.device, inputs=[x, self.P, -(-n // tk), y])
            if self.gemm_cast is not None:
                wp.launch(cast_copy, y.size, device=m.device, inputs=list(to_state))
            return False
        if self.product == "packed":
            T, W = self.packed_block, self.packed_group
            wp.launch(self.packed, (-(-self.block_row.shape[0] // W), self.groups, W * T), block_dim=W * T,
                      device=m.device,
                      inputs=[self.P, self.block_row, self.block_col, self.t1_2d if self.packed_stage_x else self.t1,
                              n, self.groups, self.num_robots,
                              self.t2_flat, S, F, m.scalar(tol_sq), cg_step])
        else:
            wp.launch(self.kernels["dense_apply"], (self.chunks, self.groups, n), device=m.device,
                      inputs=[self.P, self.t1, n, self.chunk, self.groups, self.num_robots, self.t2_flat,
                              S, F, m.scalar(tol_sq), cg_step])
        return True

    def _matvec(self, x, y, z, alpha, beta):
        m, k = self.model, self.kernels
        if self.product in ROW_PRODUCTS:
            wp.launch(k["rotate_transpose_nodes"], m.num_nodes, device=m.device, inputs=[self.R, x, self.gemm_in])
            self._product(None, None, 0.0, 0)
        else:
            wp.launch(k["rotate_transpose"], m.num_nodes, device=m.device,
                      inputs=[self.R, x, self.robot_nodes, self.groups, self.t1_flat])
            self.t2.zero_()
            self._product(*self._no_cg, 0.0, 0)
        wp.launch(k["rotate_axpby"], m.num_nodes, device=m.device,
                  inputs=[self.R, self.t2, y, m.scalar(alpha), m.scalar(beta), z])


class RotatedTwoLevel:
    """z = D^{-1} r + R V Lambda^{-1} V^T R^T r (see the module docstring), for a step of h seconds.

    Args:
        solver: the ImplicitEuler whose model and buffers it uses.
        h: the time step [s] A_0 is built for.
        coarse_modes: k, the number of softest modes of A_0 in the coarse space (computed once on
            the host by shift-invert Lanczos, scipy eigsh), shared by the robots of a batch.
        blocks: (robots, nodes per robot) when the caller has checked the batch already.
        tile: (robots, columns, inner) of one thread block's tile in the two products
            [R^T r_1 ... R^T r_B]^T V and its result times Lambda^{-1} V^T (Warp tile gemm).
        gemm_min_robots: below this many robots the restriction V^T R^T r runs as one thread
            block per (mode, robot) reduction (kernels/precond.py row_dot) instead of the tile gemm.
        block_dim: threads per block of those kernels.
    """

    name = "rotated-two-level"
    fused_layout = LAYOUT_NODES

    def __init__(self, solver, h, *, coarse_modes=64, blocks=None, tile=(16, 64, 32), block_dim=128,
                 gemm_min_robots=16):
        m = self.model = solver.model
        self.num_robots, self.robot_nodes = _same_mesh_blocks(m, blocks, self.name)
        n = 3 * self.robot_nodes
        k = int(coarse_modes)
        if not 1 <= k < n:
            raise ModelError(f"coarse_modes must be between 1 and {n - 1} (the DOFs of a robot, less one); got {k}")
        self.h, self.coarse_modes = float(h), k
        A0 = rest_matrix(solver, self.h, self.robot_nodes).tocsc()
        lam, V = spla.eigsh(A0, k=k, sigma=0.0, which="LM")
        if np.any(lam <= 0):
            raise ModelError("the rest-shape step matrix is not positive definite; check the material and the fixed "
                             "nodes")
        self.eigenvalues = lam
        dev, N, B = m.device, m.num_nodes, self.num_robots
        self.jacobi = BlockJacobi(solver)
        self.rotations = NodalRotations(solver)
        self.R = self.rotations.R
        self.kernels = self.rotations.kernels
        self.V = wp.array(V.astype(m.np_dtype), dtype=m.scalar, device=dev)  # n x k
        self.restrict_by_rows = B < int(gemm_min_robots)
        if self.restrict_by_rows:
            self.Vt = wp.array(np.ascontiguousarray(V.T).astype(m.np_dtype), dtype=m.scalar, device=dev)  # k x n
            self.row_dot = row_dot_kernel(m.scalar)
        self.W = wp.array((V / lam).T.astype(m.np_dtype), dtype=m.scalar, device=dev)  # Lambda^{-1} V^T, k x n
        self.gemm_in = wp.zeros(N, dtype=m.vec3, device=dev)  # R^T r, robot b's as row b of a B x n matrix
        self.gemm_rows = self.gemm_in.view(m.scalar).reshape((B, n))
        self.coarse = wp.zeros((B, k), dtype=m.scalar, device=dev)
        self.t2 = wp.zeros(N, dtype=m.vec3, device=dev)  # V Lambda^{-1} V^T R^T r
        self.t2_rows = self.t2.view(m.scalar).reshape((B, n))
        self.tile = tuple(int(t) for t in tile)
        self.block_dim = int(block_dim)
        self.gemm = tile_gemm_kernel(m.scalar, *self.tile)
        self.fused_PA, self.fused_Y = self.R, self.t2
        self.fused_PB, self.fused_YB = self.jacobi.inv, None  # D^{-1} times the fused CG's own residual
        self.operator = wla.LinearOperator((3 * N, 3 * N), m.mat33, dev, self._matvec)

    def update(self):
        """Block Jacobi of the new matrix and the nodal rotations of the last assembly."""
        self.jacobi.update()
        self.rotations.update()

    def _coarse(self):
        m, B, n, k = self.model, self.num_robots, 3 * self.robot_nodes, self.coarse_modes
        tm, tn, tk = self.tile
        if self.restrict_by_rows:
            bd = 1 if m.device.is_cpu else self.block_dim
            wp.launch(self.row_dot, (k, B, bd), block_dim=bd, device=m.device,
                      inputs=[self.Vt, self.gemm_rows, self.coarse])
        else:
            wp.launch_tiled(self.gemm, dim=[-(-B // tm), -(-k // tn)], block_dim=self.block_dim, device=m.device,
                            inputs=[self.gemm_rows, self.V, -(-n // tk), self.coarse])
        wp.launch_tiled(self.gemm, dim=[-(-B // tm), -(-n // tn)], block_dim=self.block_dim, device=m.device,
                        inputs=[self.coarse, self.W, -(-k // tk), self.t2_rows])

    def fused_buffers(self):
        """The coarse product's output t2 and input gemm_in (see RotatedRestInverse.fused_buffers)."""
        return dict(y=self.t2, inp_nodes=self.gemm_in, nodes_per_robot=self.robot_nodes, groups=1)

    def fused_product(self, S, F, tol_sq):
        """t2 = V Lambda^{-1} V^T (R^T r) from the input the fused CG wrote (gemm_in); the robot
        step is left to the CG (False)."""
        self._coarse()
        return False

    def _matvec(self, x, y, z, alpha, beta):
        m, kk = self.model, self.kernels
        wp.launch(kk["rotate_transpose_nodes"], m.num_nodes, device=m.device, inputs=[self.R, x, self.gemm_in])
        self._coarse()
        wp.launch(kk["two_level_axpby"], m.num_nodes, device=m.device,
                  inputs=[self.jacobi.inv, x, self.R, self.t2, y, m.scalar(alpha), m.scalar(beta), z])


def make_preconditioner(name, solver, h, *, dense_max_dofs=12000, storage="float32", product="auto",
                        coarse_modes=64, options=None):
    """The preconditioner `name` (one of PRECONDITIONERS) for `solver` at step h [s].

    "auto" takes the rotated rest inverse where every robot has at most `dense_max_dofs`
    DOFs and a batch shares one mesh, block Jacobi otherwise. `product`: the rotated rest
    inverse's dense product (RotatedRestInverse); `coarse_modes`: the two-level one's coarse
    space (RotatedTwoLevel); `options`: further keyword arguments of the class built (of
    RotatedRestInverse: tile, block_dim, packed_block, ...; of RotatedTwoLevel: tile, ...)."""
    if name not in PRECONDITIONERS:
        raise ModelError(f"preconditioner must be one of {PRECONDITIONERS}; got {name!r}")
    options = dict(options or {})
    if name == "block-jacobi":
        return _build(BlockJacobi, options, solver)
    if name == "rotated-two-level":
        return _build(RotatedTwoLevel, options, solver, h, coarse_modes=coarse_modes)
    blocks = _robot_blocks(solver.model)
    if name == "auto" and (blocks is None or 3 * blocks[1] > dense_max_dofs):
        log.info("warp-cg: block-Jacobi preconditioner (%s)",
                 "mixed batch" if blocks is None else f"{3 * blocks[1]} DOFs per robot > {dense_max_dofs}")
        return BlockJacobi(solver)
    return _build(RotatedRestInverse, options, solver, h, storage=storage, blocks=blocks, product=product)


def _build(cls, options, *args, **kwargs):
    """cls(*args, **kwargs, **options), the options' names checked against cls's keyword arguments."""

    allowed = [p.name for p in inspect.signature(cls.__init__).parameters.values()
               if p.kind == p.KEYWORD_ONLY and p.name not in kwargs]
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        raise ModelError(f"preconditioner_options {unknown} are not options of {cls.name!r}; "
                         f"it takes {allowed or 'none'}")
    return cls(*args, **kwargs, **options)
