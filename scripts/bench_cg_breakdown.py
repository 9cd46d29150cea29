"""Where the time of a fused-CG iteration goes, for one robot or a batch (on CUDA).

The step of one 1577-node trunk is latency-bound on a GPU (BENCHMARKS.md): its CG iteration
costs several times the bytes it moves. This script times each launch of an iteration alone,
replayed `--reps` times from one CUDA graph (so a figure is the kernel's duration plus the
graph's gap between dependent kernels, as inside the solve), for the variants that aim at
that latency:

- the vector kernels (cg_update, cg_matvec) at several threads per block (`--block-dims`),
  and the matrix product as one thread per node ("rows"), per nonzero block ("blocks") or per block
  on or above the diagonal ("upper": half the blocks read, each adding its transpose too);
- the packed dense product (`--packed T:x`, x "global", "shared" or "wN": its block size, and
  where its x segments are read from or how many blocks one thread block takes;
  warpsoft.solvers.experimental.StagedPackedRestInverse packed_block, stage_x, blocks_per_group);
- two references: an empty kernel (the graph's cost per dependent launch) and one read of the
  packed inverse by a plain streaming kernel (what its bytes cost at this card's bandwidth).

It also times the whole captured step (median of `--steps`) and reports the part of it outside
the CG iterations (assembly, rotations, right-hand side, initial guess, loop tests).

With `--batch B` the same is done for B copies of the trunk as one block-diagonal system
(warpsoft.sim.batch, tensions uniform in [0, 0.1] N per cable) with the batch's dense product
(`--batch-product`, "gemm" by default: the tiled matrix-matrix product over the robots), so
that the batch's iteration is split into its vector kernels, its dense product and its sparse
matrix product (the packed variants are one robot's and are skipped); the products of
`--compare-products` (the dense gemm and the HODLR form's) are also timed alone, side by side.

    python scripts/bench_cg_breakdown.py --device cuda:0 --equilibrium-cache out/eq
    python scripts/bench_cg_breakdown.py --device cuda:0 --equilibrium-cache out/eq --size 700 --batch 1024
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import warp as wp

import warpsoft as ws
from warpsoft.sim.batch import batch
from warpsoft.solvers import FusedCG, ImplicitEuler, RotatedRestInverse
from warpsoft.solvers.experimental import (BlasRestInverse, GatherAssembly, HODLRRestInverse,
                                           StagedPackedRestInverse)
from warpsoft.solvers.fused_cg import FusedCGLoop

from _common import equilibrium_positions, guess_spec, robot_for, time_steps

ROW_PRODUCTS = ("gemm", "hodlr", "blas")  # the batch products taking the robots' residuals as rows
ASSEMBLIES = {"atomic": None, "gather": GatherAssembly}


def rest_inverse(product, storage, **options):
    """The rest-inverse preconditioner (options) of a batch product."""
    if product == "hodlr":
        return HODLRRestInverse(storage=storage, **options)
    if product == "blas":
        return BlasRestInverse(storage=storage, **options)
    return RotatedRestInverse(product=product, storage=storage, **options)


@wp.kernel
def empty_kernel(a: wp.array(dtype=wp.float32)):
    i = wp.tid()
    if i < 0:
        a[0] = 1.0


@wp.kernel
def stream_read(a: wp.array(dtype=wp.vec4), out: wp.array(dtype=wp.float32)):
    # one thread per vec4: the loads must stay (a result is written when it is not finite)
    i = wp.tid()
    v = a[i]
    s = v[0] + v[1] + v[2] + v[3]
    if not wp.isfinite(s):
        out[0] = s


def per_launch_us(fn, device, reps, replays=15):
    """Median time of one call of `fn` [us] over `replays` replays of a graph holding `reps` calls."""
    fn()
    wp.synchronize_device(device)
    if device.is_cpu:  # no graphs: plain calls
        ts = []
        for _ in range(3):
            t = time.perf_counter()
            for _ in range(reps):
                fn()
            wp.synchronize_device(device)
            ts.append(time.perf_counter() - t)
        return 1e6 * float(np.median(ts)) / reps
    with wp.ScopedCapture(device) as cap:
        for _ in range(reps):
            fn()
    wp.capture_launch(cap.graph)
    wp.synchronize_device(device)
    ts = []
    for _ in range(replays):
        t = time.perf_counter()
        wp.capture_launch(cap.graph)
        wp.synchronize_device(device)
        ts.append(time.perf_counter() - t)
    return 1e6 * float(np.median(ts)) / reps


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--size", default="1550", choices=["1k-tets", "700", "1550"])
    ap.add_argument("--dtype", default="float64", choices=["float32", "float64"])
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--reps", type=int, default=200, help="launches per graph")
    ap.add_argument("--tol", type=float, default=1e-6)
    ap.add_argument("--block-dims", type=int, nargs="*", default=[32, 64, 128, 256])
    ap.add_argument("--packed", nargs="*", default=["32:global", "32:shared", "64:global", "64:shared", "32:w4"],
                    help="packed products timed, as block:x with x global, shared (x staged) or wN (N blocks "
                         "per thread block)")
    ap.add_argument("--equilibrium-cache", default=None)
    ap.add_argument("--batch", type=int, default=1, help="robots in the batch (1: one robot, packed product)")
    ap.add_argument("--batch-product", default="gemm", choices=["gemm", "gemv", "hodlr", "blas"],
                    help="the batch's dense product (RotatedRestInverse product; hodlr, blas: "
                         "warpsoft.solvers.experimental), its inverse in the state's type")
    ap.add_argument("--compare-products", nargs="*", default=["gemm", "hodlr"],
                    help="with --batch: also time these products alone, as product[:storage] (gemm, hodlr or "
                         "blas: cuBLAS, warpsoft.solvers.experimental.blas; the inverse in the state's type unless storage, "
                         "float32 or float64, says otherwise)")
    ap.add_argument("--hodlr-max-k-tiles", type=int, nargs="*", default=[8, 0],
                    help="the hodlr products compared (HODLRRestInverse max_k_tiles; 0: no split)")
    ap.add_argument("--initial-guess", default="auto")
    ap.add_argument("--assembly", nargs="*", default=["atomic", "gather"], choices=["atomic", "gather"],
                    help="the step matrix's summations timed (atomic: the default; gather: "
                         "warpsoft.solvers.experimental.GatherAssembly)")
    a = ap.parse_args(argv)
    try:
        guess = guess_spec(a.initial_guess)
    except ValueError as e:
        ap.error(str(e))
    dev = wp.get_device(a.device)
    robot = robot_for(a.size)
    q_eq = equilibrium_positions(robot, a.size, a.equilibrium_cache)
    u = np.full(robot.num_cables, 0.05)
    pre = RotatedRestInverse(product="packed")
    if a.batch > 1:
        robot, layout = batch([robot] * a.batch)
        q_eq = layout.join([q_eq] * a.batch)
        u = np.random.default_rng(a.batch).uniform(0.0, 0.1, robot.num_cables)
        pre = rest_inverse(a.batch_product, a.dtype if a.batch_product in ROW_PRODUCTS else "float32")
        a.packed = []
    sim = ws.Simulator(robot, dt=0.01, device=a.device, dtype=a.dtype, initial_positions=q_eq,
                       linear_solver=FusedCG(preconditioner=pre, tol=a.tol, guess=guess))
    for _ in range(3):
        sim.step(u)
    sec, its, _ = time_steps(sim, u, a.steps)
    step_us = 1e6 * sec
    s, m = sim.solver, sim.model
    x = wp.zeros(m.num_nodes, dtype=m.vec3, device=dev)  # scratch: the timed launches write it
    what = f"~{a.size} trunk" if a.batch == 1 else f"{a.batch} x ~{a.size} trunks, {s.preconditioner.product} product"
    print(f"# {time.strftime('%Y-%m-%d')}, {dev.name} ({a.device}), warp {wp.__version__}, {what} "
          f"({m.num_nodes} nodes, {m.nnzb} nonzero blocks), {a.dtype}, {a.reps} launches per graph, "
          f"initial guess {s.initial_guess}")
    print(f"# captured step: {step_us:.1f} us, {its:.1f} CG iterations per step")
    print("| launch | variant | us per launch |")
    print("| --- | --- | --- |")

    def row(name, variant, us):
        print(f"| {name} | {variant} | {us:.2f} |", flush=True)
        return us

    sink = wp.zeros(1, dtype=wp.float32, device=dev)
    row("empty kernel", "1 thread", per_launch_us(lambda: wp.launch(empty_kernel, 1, inputs=[sink], device=dev),
                                                  dev, a.reps))
    P0 = s.preconditioner
    flat = P0.P.flatten()
    if a.batch == 1 and flat.dtype == wp.float32 and flat.size % 4 == 0:
        v4 = flat.reshape((flat.size // 4, 4)).view(wp.vec4)
        us = per_launch_us(lambda: wp.launch(stream_read, v4.size, inputs=[v4, sink], device=dev), dev, a.reps)
        row("stream read of the stored inverse", f"{flat.size * 4 / 1e6:.1f} MB, {flat.size * 4 / us / 1e3:.0f} GB/s",
            us)
    cg = s.linear._loop  # the solver's own fused CG (made by its first solve)
    base = {}
    for mv in ("rows", "blocks", "upper"):
        for bd in a.block_dims:
            f = FusedCGLoop(s, a.tol, s.max_iterations, block_dim=bd, matvec=mv)
            if mv == "rows":
                base[bd] = row("cg_update", f"{bd} threads per block", per_launch_us(lambda: f._update(x), dev, a.reps))
            row(f"cg_matvec ({mv})", f"{bd} threads per block", per_launch_us(f._matvec, dev, a.reps))
            row(f"iteration ({mv} matvec)", f"{bd} threads per block", per_launch_us(lambda: f.iteration(x), dev, a.reps))
    it_us = per_launch_us(lambda: cg.iteration(x), dev, a.reps)
    if a.batch > 1:
        row(f"dense product ({P0.product})", "the solver's", per_launch_us(cg._precondition, dev, a.reps))
        specs = [spec.partition(":")[::2] for spec in a.compare_products]
        for product, storage in specs:
            if product not in ROW_PRODUCTS or storage not in ("", "float32", "float64"):
                sys.exit(f"--compare-products {product}:{storage}: not gemm, hodlr or blas[:float32|float64]")
        compared = [(p, st or a.dtype, k) for p, st in specs
                    for k in (a.hodlr_max_k_tiles if p == "hodlr" else [None])]
        for product, storage, k in compared:  # the batch's products side by side, on their own buffers
            opts = {} if k is None else dict(max_k_tiles=k)
            P = rest_inverse(product, storage, **opts).build(s, sim.dt)
            form = ""
            if product == "hodlr":
                form = (f", {P.hodlr_levels} levels, tol {P.hodlr_tol:g}, padded "
                        f"{P.hodlr_form.padded_multiply_adds() / (3 * P.robot_nodes) ** 2:.2f} "
                        f"n^2 multiply-adds, <= {k or 'all'} k-tiles per block")
            elif product == "blas":
                form = f", {P.blas.backend}"
            row(f"dense product ({product})", f"{P.storage}{form}",
                per_launch_us(lambda: P.fused_product(cg.S, cg.F, a.tol ** 2), dev, a.reps))
    row("iteration (the solver's own)", f"{cg.matvec}, {cg.block_dim} threads per block", it_us)
    row("outside the CG iterations", "step - iterations x iteration", step_us - its * it_us)
    # the step's parts outside the CG, last: they overwrite the solver's matrix and guess history
    st, few = sim.state, max(1, a.reps // 10)
    own = "atomic" if s.assembly is None else s.assembly.name
    for assembly in a.assembly:
        make = ASSEMBLIES[assembly]
        s_a = s if assembly == own else ImplicitEuler(m, linear_solver="fused-cg",
                                                       assembly=None if make is None else make())
        s_a.preconditioner = s.preconditioner  # its nodal rotations are refreshed too
        row("assembly", f"{assembly}: forces, blocks, cables, rhs, rotations", per_launch_us(
            lambda: s_a.assemble(st.q, s.v_k, s.y, sim.control.tensions, sim.dt, first=False), dev, few))
    if s.guess is not None:
        row("projection guess", "project + record", per_launch_us(
            lambda: (s.guess.project(s.A, s.rhs, s.dv), s.guess.record(s.dv)), dev, few))
    for spec in a.packed:
        T, where = spec.split(":")
        W = int(where[1:]) if where.startswith("w") else 1
        P = StagedPackedRestInverse(packed_block=int(T), stage_x=where == "shared",
                                    blocks_per_group=W).build(s, sim.dt)
        s.preconditioner = P
        f = FusedCGLoop(s, a.tol, s.max_iterations, block_dim=cg.block_dim, matvec=cg.matvec)
        row("packed product", f"{T}x{T} blocks, x {where}", per_launch_us(f._precondition, dev, a.reps))
        row("iteration with it", f"{T}x{T} blocks, x {where}", per_launch_us(lambda: f.iteration(x), dev, a.reps))
        s.preconditioner = P0
        print(f"[{time.strftime('%H:%M:%S')}] done {spec}", file=sys.stderr, flush=True)


if __name__ == "__main__":
    main()
