"""Preconditioners of the implicit step's CG solve on a Warp device (`WarpCG`, `FusedCG`).

The step matrix of a soft robot, A = (1 + h a) M + (h b + h^2) K(q), is stiffness-dominated:
Jacobi-preconditioned CG needs over a thousand iterations on the SoftRobots trunk at h = 0.01 s.
A factorisation of one step's matrix is a poor preconditioner a few steps later, because the
stiff element modes turn with the elements. What A changes by is the rotation of its elements,
K(q) = sum_e R_e K_e R_e^T, so `RotatedRestInverse` undoes the rotation first:

    z = R A_0^{-1} R^T r,

A_0 the step matrix at the rest shape (R_e = I), inverted densely once on the host, R the
block-diagonal of one rotation per node (the polar factor of the volume-weighted sum of the
rotations of the node's tetrahedra, refreshed on the device each step). Its cost is one dense
product per iteration (n^2 stored values for n DOFs per robot), so `AutoPreconditioner` takes it
for robots of up to `dense_max_dofs` DOFs and `BlockJacobi` (z = D^{-1} r, D the 3x3 diagonal
blocks of A) above. The robots of a batch with the same mesh share one A_0^{-1}, the first robot's
(its material and Rayleigh coefficients): for robots of other materials or damping it is a
further approximation of their own A_0^{-1}, which changes the iteration count, not the converged
solve. Iteration counts are in BENCHMARKS.md (bench_preconditioner.py).

The contract every preconditioner keeps is the `Preconditioner` protocol below. Experimental
ones (a two-level coarse correction, the rest inverse's HODLR form and library-GEMM product) are
in `warpsoft.solvers.experimental`.
"""
from __future__ import annotations

import copy
import logging
from typing import Protocol, runtime_checkable

import numpy as np
import scipy.linalg as sla
import warp as wp
import warp.optim.linear as wla

from warpsoft.errors import ModelError
from warpsoft.kernels.conjugate_gradient import LAYOUT_INTERLEAVED, LAYOUT_NODES, LAYOUT_NONE, NUM_SCALARS
from warpsoft.kernels.preconditioner_products import (cast_copy, invert_diagonal_blocks, packed_symmetric_kernel,
                                                      precond_kernels, tile_gemm_kernel)

log = logging.getLogger("warpsoft")

#: the products of RotatedRestInverse (experimental subclasses add others)
DENSE_PRODUCTS = ("auto", "gemv", "packed", "gemm")


@runtime_checkable
class Preconditioner(Protocol):
    """What the device CG solvers need of a preconditioner.

    A preconditioner object is first a set of options; `build(solver, h)` returns a new object
    of the same kind bound to one `ImplicitEuler` and step h [s], with its device arrays. The
    bound object provides:

    - `operator`: a warp.optim.linear.LinearOperator z = P r (for `WarpCG`);
    - `update()`: launched after every assembly of the step matrix (no host synchronisation);
    - for `FusedCG` (kernels/conjugate_gradient.py): `fused_layout` (where the CG writes the
      product's input), `fused_PA`, `fused_Y`, `fused_PB`, `fused_YB` (the preconditioned
      residual at node i is u_i = PA_i Y_i + PB_i YB_i; a Y of None is the CG's own residual, a
      PB of None no second term), `fused_buffers()` (the product's input and output arrays) and
      `fused_product(S, F, tol_sq)` (launch the product; True if it also took the CG's robot
      step).

    Nothing a bound preconditioner launches synchronises with the host, so a step can be
    captured in a CUDA graph.
    """

    name: str

    def build(self, solver, h: float) -> "Preconditioner": ...

    def update(self) -> None: ...

    def fused_buffers(self) -> dict: ...

    def fused_product(self, S, F, tol_sq) -> bool: ...


class _Options:
    """Options now, device arrays after `build`: build copies the options and sets up the copy."""

    h = None  # the step [s] a bound preconditioner was built for (None: options only)

    def build(self, solver, h, **kwargs):
        """A new preconditioner with these options, bound to `solver` for steps of h [s]."""
        bound = copy.copy(self)
        bound._setup(solver, float(h), **kwargs)
        return bound

    def _setup(self, solver, h):
        raise NotImplementedError

    def __repr__(self):
        opts = ", ".join(f"{k}={v!r}" for k, v in self.options().items())
        return f"{type(self).__name__}({opts})"

    def options(self) -> dict:
        return {}


class BlockJacobi(_Options):
    """z = D^{-1} r, D the 3x3 diagonal blocks of the step matrix (refreshed by `update`).
    Any robot size, any batch; no options."""

    name = "block-jacobi"
    fused_layout = LAYOUT_NONE
    fused_PB = fused_YB = None

    def _setup(self, solver, h):
        m = solver.model
        self.model, self.A, self.h = m, solver.A, h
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
        wp.launch(invert_diagonal_blocks, m.num_nodes, inputs=[self.A.values, self.diag, self.inv], device=m.device)

    def _matvec(self, x, y, z, alpha, beta):
        m = self.model
        wp.launch(self.kernels["rotate_axpby"], m.num_nodes, device=m.device,
                  inputs=[self.inv, x, y, m.scalar(alpha), m.scalar(beta), z])


def same_mesh_blocks(model, blocks, name):
    """(robots, nodes per robot) of a batch whose robots share one mesh (`blocks` when the caller
    has checked already), or a ModelError naming preconditioner `name`."""
    blocks = robot_blocks(model) if blocks is None else blocks
    if blocks is None:
        raise ModelError(f"the {name} preconditioner needs every robot of a batch to have the same "
                         "mesh and fixed nodes; use BlockJacobi() for mixed batches")
    return blocks


def rest_matrix(solver, h, robot_nodes):
    """A_0 of the first robot: the step matrix (1 + h a) M + (h b + h^2) K_0 at step h [s]
    assembled at the rest shape with that robot's Rayleigh a, b, on the host (scipy BSR; only the
    first robot's blocks travel: a batch is block-diagonal)."""
    m = solver.model
    zero_v = wp.zeros(m.num_nodes, dtype=m.vec3, device=m.device)
    tens = wp.zeros(max(m.num_cables, 1), dtype=m.scalar, device=m.device)
    solver.assemble(m.X, zero_v, m.X, tens, h, first=True)
    return solver.step_matrix(block_rows=robot_nodes)


class NodalRotations:
    """R_i, one rotation per node: the polar factor of the volume-weighted sum of the rotations of
    the tetrahedra around node i (the element rotations of the solver's last assembly, solver.rot).
    `newton`: None (default) the SVD-based polar factor with the model's polar_iterations
    refinements, as the elements' own; an integer k: k Newton steps X <- (X + X^{-T}) / 2 from the
    normalised sum instead (no SVD, several times cheaper; rotations near enough for a
    preconditioner, kernels/block_cholesky.py polar_newton)."""

    def __init__(self, solver, newton=None):
        m = self.model = solver.model
        self.newton = None if newton is None else int(newton)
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
        if self.newton is None:
            wp.launch(k["nodal_rotations"], m.num_nodes, device=m.device, inputs=[self.acc, m.polar_iterations, self.R])
        else:
            from warpsoft.kernels.block_cholesky import polar_newton_kernel

            wp.launch(polar_newton_kernel(m.scalar), m.num_nodes, device=m.device, inputs=[self.acc, self.newton, self.R])


def robot_blocks(model):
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


class RotatedRestInverse(_Options):
    """z = R A_0^{-1} R^T r (see the module docstring).

    Args:
        storage: scalar type of the stored dense inverse, "float32" (default: half the bytes
            per CG iteration; a preconditioner needs no more) or "float64".
        product: how the dense product runs: "gemv" (a thread per column chunk, robot group
            and DOF; one load of A_0^{-1} serves `robots_per_thread` robots), "packed" (only the
            upper-triangle blocks of the symmetric A_0^{-1} are stored, `packed_block` square, and
            each is read once for both of its products: half the bytes), "gemm" (a tiled
            matrix-matrix product over the robots of a batch, one load of a tile serving `tile[0]`
            robots from shared memory; where the storage type is not the state's, the robots' rows
            are converted to it and back around the product), or "auto" (default: gemm for
            batches of at least `gemm_min_robots` robots, packed for one robot, gemv otherwise:
            the fastest of each case on an H100, BENCHMARKS.md).
        robots_per_thread: robots of a batch sharing each load of A_0^{-1} in one thread of the
            gemv and packed products (default: all of them up to 8).
        tile: (robots, DOFs, inner) of one thread block's tile in the gemm product
            [R^T x_1 ... R^T x_B]^T A_0^{-1} (A_0^{-1} is symmetric).
        gemm_min_robots: the smallest batch "auto" gives the gemm product.
        block_dim: CUDA threads per block of the gemm product.
        packed_block: the block size of the packed product (its threads per block).
    """

    name = "rotated-rest-inverse"
    fused_PB = fused_YB = None
    products = DENSE_PRODUCTS
    # the packed kernel's variants (warpsoft.solvers.experimental.StagedPackedRestInverse sets them)
    packed_group, packed_stage_x = 1, False

    def __init__(self, *, storage="float32", product="auto", robots_per_thread=None, tile=(64, 64, 32),
                 gemm_min_robots=64, block_dim=128, packed_block=32):
        if storage not in ("float32", "float64"):
            raise ModelError(f"RotatedRestInverse: storage must be 'float32' or 'float64'; got {storage!r}")
        if product not in self.products:
            raise ModelError(f"{type(self).__name__}: product must be one of {self.products}; got {product!r}")
        self.storage, self.product = storage, product
        self.robots_per_thread = None if robots_per_thread is None else int(robots_per_thread)
        self.tile = tuple(int(t) for t in tile)
        self.gemm_min_robots, self.block_dim, self.packed_block = int(gemm_min_robots), int(block_dim), int(packed_block)

    def options(self):
        return dict(storage=self.storage, product=self.product)

    @property
    def row_layout(self) -> bool:
        """The product takes the robots' rotated residuals as the rows of a B x n matrix (gemm_rows)
        in the inverse's storage type, and writes t2 the same way."""
        return self.product == "gemm"

    def _setup(self, solver, h, blocks=None):
        m = self.model = solver.model
        self.num_robots, self.robot_nodes = same_mesh_blocks(m, blocks, self.name)
        n = 3 * self.robot_nodes
        pscalar = wp.float32 if self.storage == "float32" else wp.float64
        same_type = pscalar == m.scalar
        if self.product == "auto":
            if self.num_robots >= self.gemm_min_robots:
                self.product = "gemm"
            else:
                self.product = "packed" if self.num_robots == 1 else "gemv"
        self.h = h
        RB = min(self.num_robots, 8) if self.robots_per_thread is None else self.robots_per_thread
        self.robots_per_thread = RB
        self.kernels = precond_kernels(m.scalar, pscalar, RB)
        self.groups = (self.num_robots + RB - 1) // RB
        # columns per thread: enough threads (~2^18) to cover the card's latency, few atomics
        self.chunk = int(max(32, min(1024, -(-n * n * self.groups // (1 << 18)))))
        self.chunks = -(-n // self.chunk)
        A0inv = self.dense_inverse(rest_matrix(solver, self.h, self.robot_nodes).toarray()).astype(np.dtype(self.storage))
        if self.product == "packed":
            T = self.packed_block
            nb = -(-n // T)
            I, J = np.triu_indices(nb)
            padded = np.zeros((nb * T, nb * T), dtype=A0inv.dtype)
            padded[:n, :n] = A0inv
            stored = padded.reshape(nb, T, nb, T).transpose(0, 2, 1, 3)[I, J]  # (blocks, T, T)
            self.P = wp.array(stored.reshape(-1, T), dtype=pscalar, device=m.device)
            self.block_row = wp.array(I.astype(np.int32), dtype=wp.int32, device=m.device)
            self.block_col = wp.array(J.astype(np.int32), dtype=wp.int32, device=m.device)
            self.packed = self._packed_kernel(m.scalar, pscalar, RB, T)
            rows = nb * T
        else:
            self._store(A0inv, pscalar)
            rows = n
        del A0inv
        N, dev = m.num_nodes, m.device
        self.rotations = NodalRotations(solver)
        self.R = self.rotations.R
        self.t2 = wp.zeros(N, dtype=m.vec3, device=dev)  # the product A_0^{-1} R^T r, one vec3 per node
        if self.row_layout:
            # R^T r of robot b as row b of a B x n matrix (the nodes are robot-major), times A_0^{-1}
            self.gemm_in = wp.zeros(N, dtype=m.vec3, device=dev)
            self.gemm_rows = self.gemm_in.view(m.scalar).reshape((self.num_robots, n))
            self.t2_rows = self.t2.view(m.scalar).reshape((self.num_robots, n))
            # the product's input and output rows in the storage type, where it is not the state's,
            # with the flat views of both sides of each conversion
            self.gemm_cast = None
            if not same_type:
                x, y = (wp.zeros((self.num_robots, n), dtype=pscalar, device=dev) for _ in range(2))
                self.gemm_cast = (x, y, (self.gemm_rows.flatten(), x.flatten()), (y.flatten(), self.t2_rows.flatten()))
            self._rows_ready(pscalar)
            self.fused_layout = LAYOUT_NODES
        else:
            # R^T r, DOF-major with the robots of a group interleaved (see kernels/preconditioner_products.py)
            self.t1 = wp.zeros(rows * self.groups, dtype=self.kernels["vecRB"], device=dev)
            self.t1_flat = self.t1.view(m.scalar).flatten()
            self.t1_2d = self.t1_flat.reshape((rows, self.groups * RB))  # the staged packed product's x
            self.t2_flat = self.t2.view(m.scalar).flatten()
            self.fused_layout = LAYOUT_INTERLEAVED
            self._no_cg = (wp.zeros((1, NUM_SCALARS), dtype=m.scalar, device=dev), wp.zeros(1, dtype=wp.int32, device=dev))
        self.fused_PA, self.fused_Y = self.R, self.t2
        n3 = 3 * N
        self.operator = wla.LinearOperator((n3, n3), m.mat33, dev, self._matvec)

    # the hooks experimental subclasses override: how the inverse is stored and multiplied
    def _store(self, A0inv, pscalar):
        """Store A_0^{-1} for the gemv or row-layout product (self.P) and make its kernel."""
        self.P = wp.array(A0inv, dtype=pscalar, device=self.model.device)
        if self.row_layout:
            self.gemm = tile_gemm_kernel(pscalar, *self.tile)

    def _rows_ready(self, pscalar):
        """Called once the row-layout buffers exist (gemm_rows, t2_rows, gemm_cast)."""

    def _packed_kernel(self, scalar, pscalar, RB, T):
        return packed_symmetric_kernel(scalar, pscalar, RB, T, self.packed_stage_x, self.packed_group)

    def _packed_launch(self, n, S, F, tol_sq, cg_step):
        """The packed product: a thread block of packed_group * T threads per packed_group stored
        blocks and robot group (x staged as its 2D view where packed_stage_x)."""
        m, T, W = self.model, self.packed_block, self.packed_group
        wp.launch(self.packed, (-(-self.block_row.shape[0] // W), self.groups, W * T), block_dim=W * T,
                  device=m.device,
                  inputs=[self.P, self.block_row, self.block_col, self.t1_2d if self.packed_stage_x else self.t1,
                          n, self.groups, self.num_robots, self.t2_flat, S, F, m.scalar(tol_sq), cg_step])

    def _row_product(self, x, y):
        """y = x A_0^{-1} for the robots' rows x (B x n, the storage type)."""
        tm, tn, tk = self.tile
        n = 3 * self.robot_nodes
        wp.launch_tiled(self.gemm, dim=[-(-self.num_robots // tm), -(-n // tn)], block_dim=self.block_dim,
                        device=self.model.device, inputs=[x, self.P, -(-n // tk), y])

    def stored_arrays(self):
        """The device arrays the product reads each CG iteration."""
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
        the fused CG's kernels (kernels/conjugate_gradient.py: y, inp_flat or inp_nodes,
        nodes_per_robot, groups and robots_per_group, the robots interleaved in one entry of t1)."""
        io = dict(y=self.t2, nodes_per_robot=self.robot_nodes, groups=self.groups,
                  robots_per_group=self.robots_per_thread)
        if self.row_layout:
            return dict(io, inp_nodes=self.gemm_in)
        return dict(io, inp_flat=self.t1_flat)

    def fused_product(self, S, F, tol_sq):
        """t2 = A_0^{-1} (R^T r) from the input the fused CG wrote (t1 or gemm_in), t2 zeroed by it where
        the product accumulates. gemv and packed also take the CG's robot step (True)."""
        return self._product(S, F, tol_sq, 1)

    def _product(self, S, F, tol_sq, cg_step):
        m = self.model
        n = 3 * self.robot_nodes
        if self.row_layout:
            if self.gemm_cast is None:
                x, y = self.gemm_rows, self.t2_rows
            else:
                x, y, to_storage, to_state = self.gemm_cast
                wp.launch(cast_copy, x.size, device=m.device, inputs=list(to_storage))
            self._row_product(x, y)
            if self.gemm_cast is not None:
                wp.launch(cast_copy, y.size, device=m.device, inputs=list(to_state))
            return False
        if self.product == "packed":
            self._packed_launch(n, S, F, tol_sq, cg_step)
        else:
            wp.launch(self.kernels["dense_apply"], (self.chunks, self.groups, n), device=m.device,
                      inputs=[self.P, self.t1, n, self.chunk, self.groups, self.num_robots, self.t2_flat,
                              S, F, m.scalar(tol_sq), cg_step])
        return True

    def _matvec(self, x, y, z, alpha, beta):
        m, k = self.model, self.kernels
        if self.row_layout:
            wp.launch(k["rotate_transpose_nodes"], m.num_nodes, device=m.device, inputs=[self.R, x, self.gemm_in])
            self._product(None, None, 0.0, 0)
        else:
            wp.launch(k["rotate_transpose"], m.num_nodes, device=m.device,
                      inputs=[self.R, x, self.robot_nodes, self.groups, self.t1_flat])
            self.t2.zero_()
            self._product(*self._no_cg, 0.0, 0)
        wp.launch(k["rotate_axpby"], m.num_nodes, device=m.device,
                  inputs=[self.R, self.t2, y, m.scalar(alpha), m.scalar(beta), z])


class AutoPreconditioner(_Options):
    """The rotated rest inverse where every robot has at most `dense_max_dofs` DOFs and a batch
    shares one mesh, block Jacobi otherwise (the default of the device solvers).

    Args:
        dense_max_dofs: the largest robot (in DOFs) given the dense rest inverse (its n^2 stored
            values are read every CG iteration).
        rest_inverse: the RotatedRestInverse options used where it is taken.
    """

    name = "auto"

    def __init__(self, dense_max_dofs=12000, rest_inverse=None):
        self.dense_max_dofs = int(dense_max_dofs)
        self.rest_inverse = RotatedRestInverse() if rest_inverse is None else rest_inverse

    def options(self):
        return dict(dense_max_dofs=self.dense_max_dofs, rest_inverse=self.rest_inverse)

    def build(self, solver, h):
        blocks = robot_blocks(solver.model)
        if blocks is None or 3 * blocks[1] > self.dense_max_dofs:
            log.info("device CG: block-Jacobi preconditioner (%s)",
                     "mixed batch" if blocks is None else f"{3 * blocks[1]} DOFs per robot > {self.dense_max_dofs}")
            return BlockJacobi().build(solver, h)
        return self.rest_inverse.build(solver, h, blocks=blocks)


#: the string shortcuts of the preconditioners
PRECONDITIONERS = {"auto": AutoPreconditioner, "block-jacobi": BlockJacobi, "rotated-rest-inverse": RotatedRestInverse}


def as_preconditioner(spec) -> Preconditioner:
    """A preconditioner object from `spec`: one already (returned as is) or one of the names of
    PRECONDITIONERS ("auto", "block-jacobi", "rotated-rest-inverse"), with default options."""
    if isinstance(spec, str):
        if spec not in PRECONDITIONERS:
            raise ModelError(f"preconditioner must be one of {tuple(PRECONDITIONERS)} or a preconditioner object "
                             f"(warpsoft.solvers: BlockJacobi(), RotatedRestInverse(...)); got {spec!r}")
        return PRECONDITIONERS[spec]()
    if not callable(getattr(spec, "build", None)):
        raise ModelError(f"preconditioner must be a name or an object with build(solver, h) (the Preconditioner "
                         f"protocol of warpsoft.solvers.preconditioners); got {type(spec).__name__}")
    return spec
