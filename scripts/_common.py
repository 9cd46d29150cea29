"""Helpers shared by the benchmark and check scripts (not a script itself; the scripts import it
from their own folder, and never each other).

- the trunks: `SHARED` (the SoftRobots trunk's folder), `shared_trunk()` (ws.softrobots_trunk),
  `generated_trunk()` and `robot_for(key)` (ws.trunk_robot at the sizes of RESOLUTIONS), and
  `equilibrium_positions` (a robot's static equilibrium, cached on disk);
- `time_steps`: the median wall time of a step;
- parsers of the scripts' option specs into solver objects: `guess_spec`, `gemm_specs`,
  `blas_specs`;
- scipy references of the preconditioner studies: `cg_iterations`, `nodal_rotations`;
- the certificates' studies: `modal_projection` (a modal basis), `FactorCounter`, `timed_factorisations`;
- the GPU floors: `copy_bandwidth` (a device-to-device copy) and `cg_iteration_bytes`.
"""
from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import scipy.sparse.linalg as spla
import warp as wp

import warpsoft as ws
from warpsoft.control import inertia
from warpsoft.solvers import ProjectionGuess
from warpsoft.solvers.initial_guess import INITIAL_GUESSES, PROJECTION

# ../shared beside the repository (as CI has it), or WARPSOFT_SHARED
SHARED = Path(os.environ.get("WARPSOFT_SHARED", Path(__file__).resolve().parents[2] / "shared")) / "meshes" / "softrobots-trunk"

# key -> preset or (n_radial, n_axial, sectors) of the generated trunk
RESOLUTIONS = {"1k-tets": (2, 8, 6), "700": None, "1550": "paper", "20k-tets": (4, 80, 7), "100k-tets": (6, 160, 8)}


def have_shared() -> bool:
    return (SHARED / "trunk.vtk").exists()


def shared_trunk():
    """The SOFA SoftRobots trunk (709 nodes, 1972 tets, 8 cables; uniform mass 0.042 kg) from SHARED."""
    return ws.softrobots_trunk(SHARED)


def generated_trunk(preset="softrobots", resolution=None):
    """The generated trunk (ws.trunk_robot: the SoftRobots scene's material, damping, base and cables)."""
    if resolution is not None:
        return ws.trunk_robot(resolution=tuple(resolution))
    return ws.trunk_robot(preset=preset)


def robot_for(key):
    """The generated trunk of the size `key` (a key of RESOLUTIONS)."""
    res = RESOLUTIONS[key]
    if res is None:
        return generated_trunk("softrobots")
    if isinstance(res, str):
        return generated_trunk(res)
    return generated_trunk(resolution=res)


def equilibrium_positions(robot, key, cache_dir):
    """The robot's static equilibrium positions [m], read from `cache_dir`/equilibrium-<key>.npy when
    a file there has the robot's shape (the 100k-tet trunk's Newton solve takes minutes on the host),
    else solved and written there."""
    path = None if cache_dir is None else Path(cache_dir) / f"equilibrium-{key}.npy"
    if path is not None and path.exists():
        q = np.load(path)
        if q.shape == (robot.num_nodes, 3):
            return q
    q = robot.equilibrium().positions
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.save(path, q)
    return q


def time_steps(sim, u, steps):
    """Median wall time of one step [s] (device synchronised), CG iterations and factorisations per step."""
    s = sim.solver
    it0, f0 = s.total_iterations, s.factorizations
    times = []
    for _ in range(steps):
        t = time.perf_counter()
        sim.step(u)
        wp.synchronize_device(sim.device)
        times.append(time.perf_counter() - t)
    return float(np.median(times)), (s.total_iterations - it0) / steps, (s.factorizations - f0) / steps


def guess_spec(spec):
    """The `guess` option of an iterative solver for an --initial-guess entry: "projection:K" is
    ProjectionGuess(K), any other name (auto, zero, previous, linear, quadratic, projection) that
    guess with its defaults. ValueError for an entry that is neither."""
    name, colon, history = spec.partition(":")
    names = ("auto", PROJECTION, *INITIAL_GUESSES)
    if name not in names or (colon and (name != PROJECTION or not history.isdigit())):
        raise ValueError(f"--initial-guess {spec}: not one of {', '.join(dict.fromkeys(names))}, {PROJECTION}:K")
    return ProjectionGuess(int(history)) if colon else name


def guess_label(guess):
    """A guess option as an --initial-guess entry."""
    return f"{PROJECTION}:{guess.history}" if isinstance(guess, ProjectionGuess) else str(guess)


def gemm_specs(specs, dtype):
    """(storage, options) of each "MxNxK:threads[:storage][:hT]" in `specs`: options tile and
    block_dim (RotatedRestInverse's and HODLRRestInverse's) and, with hT, max_k_tiles (the hodlr
    product's most inner tiles per thread block; such a spec serves the hodlr product only). The
    storage defaults to the state's `dtype`."""
    out = []
    for spec in specs:
        tile, threads, *rest = spec.split(":")
        chain = [int(r[1:]) for r in rest if r.startswith("h")]
        storage = [r for r in rest if not r.startswith("h")]
        opts = dict(tile=tuple(int(t) for t in tile.split("x")), block_dim=int(threads))
        if chain:
            opts.update(max_k_tiles=chain[0])
        out.append((storage[0] if storage else dtype, opts))
    return out


def blas_specs(specs):
    """(storage, BlasRestInverse options: backend) of each "storage[:backend]" in `specs`."""
    out = []
    for spec in specs:
        storage, _, backend = spec.partition(":")
        if storage not in ("float32", "float64"):
            raise ValueError(f"--blas {spec}: the storage must be float32 or float64")
        out.append((storage, dict(backend=backend or "auto")))
    return out


MAX_ITERATIONS = 5000


def cg_iterations(A, b, apply, maxiter=MAX_ITERATIONS):
    """Iterations of scipy's CG with the preconditioner `apply` to a relative residual of 1e-6
    (maxiter if it stops there unconverged)."""
    count = [0]
    M = spla.LinearOperator(A.shape, matvec=apply)
    spla.cg(A, b, rtol=1e-6, atol=0.0, maxiter=maxiter, M=M, callback=lambda _: count.__setitem__(0, count[0] + 1))
    return count[0]


def nodal_rotations(robot, element_rotations):
    """One rotation per node: the polar factor of the volume-weighted sum of its tetrahedra's rotations."""
    acc = np.zeros((robot.num_nodes, 3, 3))
    for j in range(4):
        np.add.at(acc, robot.mesh.tets[:, j], element_rotations * robot.volumes[:, None, None])
    U, _, Vt = np.linalg.svd(acc)
    return U @ Vt


def modal_projection(lin, r_v=3, r_d=3):
    """The lowest r_v, r_d modes of (K, M), M-orthonormal, as a mass-inner-product Projection."""
    w, Phi = spla.eigsh(lin.K.tocsc(), k=max(r_v, r_d), M=lin.M.tocsc(), sigma=0.0, which="LM",
                        v0=np.random.default_rng(0).standard_normal(lin.n))
    Phi = Phi[:, np.argsort(w)]
    Phi = Phi / np.sqrt(np.einsum("ij,ij->j", Phi, lin.M @ Phi))
    Vv, Vd = Phi[:, :r_v], Phi[:, :r_d]
    return ws.Projection(Vv, Vd, lin.M @ Vv, lin.M @ Vd, inner_product="mass")


class FactorCounter:
    """Counts the sparse LDL^T factorisations (warpsoft.control.inertia) of at least `size` rows made
    while active (the unit the certificates' cost is counted in)."""

    def __init__(self, size):
        self.size, self.count, self._orig = size, 0, None

    def __enter__(self):
        self._orig = inertia._ldl_sparse

        def counted(Ah, shift, rigorous):
            if Ah.shape[0] >= self.size:
                self.count += 1
            return self._orig(Ah, shift, rigorous)
        inertia._ldl_sparse = counted
        return self

    def __exit__(self, *exc):
        inertia._ldl_sparse = self._orig


def copy_bandwidth(device, nbytes=1 << 28):
    """Device-to-device copy bandwidth [B/s], counting bytes read plus bytes written."""
    a = wp.zeros(nbytes // 4, dtype=wp.float32, device=device)
    b = wp.zeros_like(a)
    wp.copy(b, a)
    wp.synchronize_device(device)
    ts = []
    for _ in range(10):
        t = time.perf_counter()
        wp.copy(b, a)
        wp.synchronize_device(device)
        ts.append(time.perf_counter() - t)
    return 2 * nbytes / float(np.median(ts))


def cg_iteration_bytes(solver):
    """Bytes one CG iteration must move at least: BSR values + columns, the gathered x, ~6 vector
    passes, and the stored dense inverse (the rotated rest inverse) or coarse space (two-level)
    once, shared by a batch."""
    model = solver.model
    s = 8 if model.dtype == "float64" else 4
    n3 = 3 * model.num_nodes
    bsr = model.nnzb * (9 * s + 4) + model.nnzb * 3 * s + n3 * s + 6 * 2 * n3 * s
    pre = solver.preconditioner
    if hasattr(pre, "stored_arrays"):  # the rotated rest inverse: dense, packed or HODLR
        return bsr + sum(d.capacity for d in pre.stored_arrays())
    dense = [getattr(pre, name, None) for name in ("V", "W")]  # the two-level coarse space
    return bsr + sum(d.capacity for d in dense if d is not None)


def timed_factorisations(fn, size):
    """fn() -> (its result, wall time [s], sparse factorisations of >= `size` rows it made)."""
    with FactorCounter(size) as fc:
        t = time.perf_counter()
        out = fn()
        wall = time.perf_counter() - t
    return out, wall, fc.count
