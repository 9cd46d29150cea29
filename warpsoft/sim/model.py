"""Device-side data of a soft robot: the immutable `Model`, the `State` swapped
each step and the `Control` that carries actuator inputs (Newton's split).

`SoftRobot.model(device, dtype)` builds a `Model`; nothing here is changed after
that, except the values of the stiffness matrices, which are refilled on a
pattern built once.
"""
from __future__ import annotations

import numpy as np
import warp as wp
import warp.sparse as wsp

from warpsoft.kernels.cable_forces import cable_kernels
from warpsoft.kernels.corotated import fem_kernels

SCALARS = {"float64": wp.float64, "float32": wp.float32}


def scalar_type(dtype):
    """Warp scalar type for 'float64' / 'float32' (or the Warp type itself)."""
    if dtype in (wp.float64, wp.float32):
        return dtype
    try:
        return SCALARS[str(dtype)]
    except KeyError:
        raise ValueError(f"dtype must be 'float64' or 'float32'; got {dtype!r}") from None


def block_pattern(tets: np.ndarray, num_nodes: int):
    """The 3x3-block sparsity of a tetrahedral mesh, built once.

    Returns (offsets (N+1,), columns (nnzb,), rows (nnzb,), block_index (T, 16)):
    block_index[e, 4 j + k] is the position of block (tets[e, j], tets[e, k]).
    """
    r = np.repeat(tets, 4, axis=1).ravel()
    c = np.tile(tets, (1, 4)).ravel()
    diag = np.arange(num_nodes)
    keys = np.concatenate([r * num_nodes + c, diag * num_nodes + diag])
    uniq = np.unique(keys)
    rows = uniq // num_nodes
    cols = uniq % num_nodes
    offsets = np.zeros(num_nodes + 1, dtype=np.int64)
    np.cumsum(np.bincount(rows, minlength=num_nodes), out=offsets[1:])
    block_index = np.searchsorted(uniq, r * num_nodes + c).reshape(-1, 16)
    return offsets, cols, rows, block_index


def batch_block_pattern(tets: np.ndarray, num_nodes: int, node_offsets, tet_offsets):
    """block_pattern of a batch of robots (warpsoft.sim.batch), tiled from the first robot's
    where every robot has its mesh (the block-diagonal pattern of B copies), else built whole."""
    node_offsets, tet_offsets = np.asarray(node_offsets), np.asarray(tet_offsets)
    B = len(node_offsets) - 1
    n, T = np.diff(node_offsets), np.diff(tet_offsets)
    if B < 2 or np.any(n != n[0]) or np.any(T != T[0]):
        return block_pattern(tets, num_nodes)
    n, T = int(n[0]), int(T[0])
    local = tets.reshape(B, T, 4) - node_offsets[:-1, None, None]
    if not np.all(local == local[0]):
        return block_pattern(tets, num_nodes)
    off1, cols1, rows1, bi1 = block_pattern(local[0], n)
    k = len(cols1)
    shift = np.arange(B)[:, None]
    offsets = np.concatenate([[0], (off1[1:][None, :] + k * shift).ravel()])
    cols = (cols1[None, :] + n * shift).ravel()
    rows = (rows1[None, :] + n * shift).ravel()
    block_index = (bi1[None, :, :] + k * shift[:, :, None]).reshape(-1, 16)
    return offsets, cols, rows, block_index


class Model:
    """A soft robot's arrays on one device, in one precision (SI units).

    Attributes (Warp arrays on `device`): rest positions `X` [m], tetrahedra
    `tets`, inverse rest shape matrices `Bm` [1/m], volumes `vol` [m^3], Lame
    parameters `mu`, `lam` [Pa], lumped node masses `mass` [kg] (the diagonal of
    M when the mass is lumped), `fixed` (1 for a fixed node), `f_ext` gravity
    forces [N]; the Rayleigh damping D = diag(a) M + diag(b) K as `rayleigh_a` (a per node
    [1/s]), `rayleigh_b` (b per node [s]) and `rayleigh_b_tet` (b per tetrahedron [s]): the
    coefficients of each node's and element's robot (constant for one robot; exact for a batch,
    whose M and K are block-diagonal over its robots); the mass matrix `M` as BSR (3x3 blocks)
    on the mesh's pattern (`new_matrix` makes another on it, as the solvers' step matrix);
    cables as flat point/segment tables.
    """

    def __init__(self, robot, device=None, dtype="float64"):
        self.device = wp.get_device(device)
        self.scalar = scalar_type(dtype)
        self.dtype = "float64" if self.scalar == wp.float64 else "float32"
        self.np_dtype = np.float64 if self.scalar == wp.float64 else np.float32
        k = fem_kernels(self.scalar)
        self.kernels = k
        self.cable_kernels = cable_kernels(self.scalar)
        self.vec3, self.mat33 = k["vec3"], k["mat33"]
        mesh = robot.mesh
        self.num_nodes = N = mesh.num_nodes
        self.num_tets = mesh.num_tets
        dev, npd = self.device, self.np_dtype
        X = mesh.nodes
        tets = mesh.tets
        Dm = np.stack([X[tets[:, j]] - X[tets[:, 0]] for j in (1, 2, 3)], axis=2)
        self.X = wp.array(X.astype(npd), dtype=self.vec3, device=dev)
        self.tets = wp.array(tets.astype(np.int32), dtype=wp.int32, device=dev)
        self.Bm = wp.array(np.linalg.inv(Dm).astype(npd), dtype=self.mat33, device=dev)
        self.vol = wp.array(robot.volumes.astype(npd), dtype=self.scalar, device=dev)
        self.mu = wp.array(robot.mu.astype(npd), dtype=self.scalar, device=dev)
        self.lam = wp.array(robot.lam.astype(npd), dtype=self.scalar, device=dev)
        self.mass = wp.array(robot.lumped_masses.astype(npd), dtype=self.scalar, device=dev)
        self.fixed = wp.array(robot.fixed_mask.astype(np.int32), dtype=wp.int32, device=dev)
        self.f_ext = wp.array(robot.external_forces().astype(npd), dtype=self.vec3, device=dev)
        a, b = robot.rayleigh_per_node()
        self.rayleigh_a = wp.array(a.astype(npd), dtype=self.scalar, device=dev)
        self.rayleigh_b = wp.array(b.astype(npd), dtype=self.scalar, device=dev)
        # a tetrahedron's nodes belong to one robot: its b is its first node's
        self.rayleigh_b_tet = wp.array(b[tets[:, 0]].astype(npd), dtype=self.scalar, device=dev)
        self.polar_iterations = int(robot.polar_iterations)
        layout = getattr(robot, "batch_layout", None)
        # scalar-DOF offsets of independent robots in a batch (None: one robot)
        self.batch_dof_offsets = None if layout is None else 3 * np.asarray(layout.node_offsets, dtype=np.int64)
        self.batch_tet_offsets = None if layout is None else np.asarray(layout.tet_offsets, dtype=np.int64)

        if layout is None:
            offsets, cols, rows, block_index = block_pattern(tets, N)
        else:
            offsets, cols, rows, block_index = batch_block_pattern(tets, N, layout.node_offsets, layout.tet_offsets)
        self.nnzb = len(cols)
        self.block_index = wp.array(block_index.astype(np.int32), dtype=wp.int32, device=dev)
        self.block_row = wp.array(rows.astype(np.int32), dtype=wp.int32, device=dev)
        self.block_col = wp.array(cols.astype(np.int32), dtype=wp.int32, device=dev)
        self.offsets_np, self.columns_np = offsets, cols
        self.diagonal_blocks_np = np.flatnonzero(rows == cols)  # position of block (i, i) for each node i
        self._pattern = (rows, cols)
        self.M = self.new_matrix()
        self.M.values.assign(robot.mass_blocks(rows, cols).astype(npd))

        # cables: flat tables of points and segments
        cables = robot.cables
        self.num_cables = len(cables)
        pn, pw, pr, sa, sb, sc = [], [], [], [], [], []
        base = 0
        for c, cab in enumerate(cables):
            pn.append(cab.nodes)
            pw.append(cab.weights)
            pr.append(cab.rest)
            idx = base + np.arange(cab.num_points)
            sa.append(idx[:-1]); sb.append(idx[1:]); sc.append(np.full(cab.num_points - 1, c))
            base += cab.num_points
        self.num_segments = int(sum(len(s) for s in sa))
        cat = lambda parts, shape: np.concatenate(parts) if parts else np.zeros(shape)
        self.point_nodes = wp.array(cat(pn, (0, 4)).astype(np.int32), dtype=wp.int32, device=dev)
        self.point_weights = wp.array(cat(pw, (0, 4)).astype(npd), dtype=self.cable_kernels["vec4"], device=dev)
        self.point_rest = wp.array(cat(pr, (0, 3)).astype(npd), dtype=self.vec3, device=dev)
        self.seg_a = wp.array(cat(sa, (0,)).astype(np.int32), dtype=wp.int32, device=dev)
        self.seg_b = wp.array(cat(sb, (0,)).astype(np.int32), dtype=wp.int32, device=dev)
        self.seg_cable = wp.array(cat(sc, (0,)).astype(np.int32), dtype=wp.int32, device=dev)

    def robot_nodes(self):
        """(node_offsets, node_robot): the first node of each robot of a batch and one past the
        last (numpy, B + 1 entries; [0, N] for one robot), and each node's robot (numpy int32)."""
        N = self.num_nodes
        offs = self.batch_dof_offsets
        node_offsets = np.array([0, N]) if offs is None else np.asarray(offs) // 3
        node_robot = np.repeat(np.arange(len(node_offsets) - 1), np.diff(node_offsets)).astype(np.int32)
        return node_offsets, node_robot

    def new_matrix(self):
        """A zero BSR matrix (3x3 blocks of the model's scalar) on the mesh's block pattern."""
        rows, cols = self._pattern
        dev = self.device
        zeros = wp.zeros(len(rows), dtype=self.mat33, device=dev)
        A = wsp.bsr_from_triplets(
            self.num_nodes, self.num_nodes,
            wp.array(rows.astype(np.int32), dtype=wp.int32, device=dev),
            wp.array(cols.astype(np.int32), dtype=wp.int32, device=dev),
            zeros, prune_numerical_zeros=False,
        )
        if A.nnz_sync() != len(rows) or not np.array_equal(A.columns.numpy()[: len(rows)], cols):
            raise RuntimeError("warp.sparse reordered the block pattern; warpsoft needs sorted CSR blocks")
        return A

    def state(self, positions=None, velocities=None) -> "State":
        """A State at the rest shape (or the given (N, 3) positions [m] / velocities [m/s])."""
        s = State(self)
        if positions is not None:
            s.q.assign(np.asarray(positions, dtype=self.np_dtype).reshape(-1, 3))
        if velocities is not None:
            s.v.assign(np.asarray(velocities, dtype=self.np_dtype).reshape(-1, 3))
        return s

    def control(self, tensions=None) -> "Control":
        c = Control(self)
        if tensions is not None:
            c.tensions.assign(np.asarray(tensions, dtype=self.np_dtype).reshape(-1))
        return c


class State:
    """Positions `q` [m] and velocities `v` [m/s] of every node (Warp arrays)."""

    def __init__(self, model: Model):
        self.q = wp.clone(model.X)
        self.v = wp.zeros(model.num_nodes, dtype=model.vec3, device=model.device)

    def assign(self, other: "State"):
        wp.copy(self.q, other.q)
        wp.copy(self.v, other.v)


class Control:
    """Actuator inputs: cable tensions `tensions` [N], one per cable."""

    def __init__(self, model: Model):
        self.tensions = wp.zeros(max(model.num_cables, 1), dtype=model.scalar, device=model.device)
