"""Benchmark of the step loop across mesh sizes, batch sizes, precisions and solver variants (CUDA
figures on a GPU; on the CPU it runs the small cases).

Part 1, one robot: the generated trunk at ~1000, 2052 (709 nodes), 5103 (1577 nodes), ~20 000 and
~100 000 tetrahedra, each step from the static equilibrium under 0.05 N per cable: ms per step
(median), CG iterations per step, ms per CG iteration, and, on CUDA, the floor that memory
bandwidth sets for one CG iteration: the bytes one iteration must move (the BSR values and column
indices once, the vector gathers, the CG vector updates and, with the rotated rest inverse, its
dense matrix once) over the card's copy bandwidth measured here (a large device-to-device copy,
bytes read + written). Variants compared in the same run: the preconditioner (block Jacobi or the
rotated rest-shape inverse, warpsoft.solvers.preconditioners; with --two-level the experimental
RotatedTwoLevel), the CG (warp.optim.linear's "warp-cg" or
the fused "fused-cg", warpsoft.solvers.fused_cg) and, on CUDA, the step replayed as a CUDA graph or
launched from Python (warp-cg: CG's host check every 10 iterations).

Part 2, batches: B copies of the 709- and 1577-node trunks (tensions uniform in [0, 0.1] N per
cable) as one block-diagonal system (warpsoft.sim.batch) (on CUDA: each of `--solvers` with the
shared rotated rest inverse, CUDA graph; on the CPU CG on a lagged sparse LU): robot-steps
per second for each B. On CUDA the rotated rest inverse's dense product is compared in its
forms: "gemv" (one load of the float32 inverse per 8 robots), "packed" (the same with only its
upper-triangle blocks stored) and "gemm" (a tiled matrix-matrix product over the robots, the
inverse stored in the state's type), and with --products the experimental "hodlr" and "blas"
(warpsoft.solvers.experimental).

    python scripts/bench_gpu.py --device cuda:0 [--dtypes float32 float64] [--steps 20] [--sizes ...]
        [--batches 1 16 256 1024] [--json out.json]
"""
from __future__ import annotations

import argparse
import itertools
import json
import sys
import time

import numpy as np
import warp as wp

import warpsoft as ws
from warpsoft.sim.batch import batch
from warpsoft.solvers import BlockJacobi, FusedCG, LaggedLU, RotatedRestInverse, WarpCG
from warpsoft.solvers.experimental import (BlasRestInverse, FusedCGUpper, GatherAssembly, HODLRRestInverse,
                                           RotatedTwoLevel, StagedPackedRestInverse)

from _common import (RESOLUTIONS, blas_specs, cg_iteration_bytes, copy_bandwidth, equilibrium_positions, gemm_specs,
                     guess_spec, robot_for, time_steps)


def measure(sim, u, steps, warmup=3):
    """`warmup` untimed steps, at least three (kernel compilation and the preconditioner; with a
    graph, the uncaptured first step and the captures of both state-swap directions; the projected
    guess's history fills with them), then the median over `steps` timed steps: (ms/step, CG
    iterations/step, solves of the timed steps left above the tolerance)."""
    for _ in range(max(3, warmup)):
        sim.step(u)
    wp.synchronize_device(sim.device)
    failed = sim.solver.unconverged_solves
    sec, its, _ = time_steps(sim, u, steps)
    return 1e3 * sec, its, sim.solver.unconverged_solves - failed


def try_measure(sim, u, steps, label, warmup=3):
    """measure(), or None with the error printed, so that one failing variant (a kernel that does
    not compile for this card, say) does not cost the rest of the run."""
    print(f"[{time.strftime('%H:%M:%S')}] {label}", file=sys.stderr, flush=True)
    try:
        return measure(sim, u, steps, warmup)
    except Exception as e:  # noqa: BLE001 - reported and skipped, by design
        first_line = (str(e).splitlines() or [""])[0]  # MemoryError, say, has no message
        print(f"| {label} | failed: {type(e).__name__}: {first_line[:200]} |", flush=True)
        return None


def linear_solver(solver, preconditioner, tol, max_iterations, guess, fused=None):
    """The linear-solver object of a compared variant: `solver` "warp-cg" or "fused-cg" (with
    `fused` = (unroll, matvec, block_dim); matvec "upper" is the experimental FusedCGUpper)."""
    if solver == "warp-cg":
        return WarpCG(preconditioner=preconditioner, tol=tol, max_iterations=max_iterations, guess=guess)
    unroll, matvec, block_dim = fused
    cls = FusedCGUpper if matvec == "upper" else FusedCG
    return cls(preconditioner=preconditioner, tol=tol, max_iterations=max_iterations, guess=guess, unroll=unroll,
               matvec=matvec, block_dim=block_dim)


def rest_inverse(product, storage, options):
    """The rest-inverse preconditioner (options) of a batch `product`: gemv, packed, gemm
    (RotatedRestInverse), hodlr (HODLRRestInverse) or blas (BlasRestInverse)."""
    if product == "hodlr":
        return HODLRRestInverse(storage=storage, **options)
    if product == "blas":
        return BlasRestInverse(storage=storage, **options)
    return RotatedRestInverse(product=product, storage=storage, **options)


def assembly_of(name):
    """The Simulator's assembly option of an --assembly entry."""
    return GatherAssembly() if name == "gather" else None


def guess_text(sim):
    """The initial guess the solver of `sim` runs with, as an --initial-guess entry ("-": none)."""
    s = sim.solver
    if s.linear.guess is None:
        return "-"
    return s.initial_guess + (f":{s.guess.history}" if s.guess is not None else "")


def variants(device, dofs, dense_max_dofs, solvers, fused=((1, "rows", 256),), two_level=()):
    """(linear solver, preconditioner, dense product, graph, fused-cg options) compared for one robot: on the CPU its
    default solver (CG on a lagged sparse LU); on CUDA warp-cg with block Jacobi and, where the
    robot is small enough, the rotated rest inverse, each replayed as a graph or launched from
    Python, and the rotated rest inverse's packed (upper-triangle) product in a graph; fused-cg
    with each of them in a graph, for each of `fused` ((unroll, matvec, block_dim) FusedCG options),
    and with the two-level preconditioner for each of `two_level` (coarse_modes, any robot size)."""
    if wp.get_device(device).is_cpu:
        return [("scipy-lagged-lu", "-", "-", False, None)]
    dense = dofs <= dense_max_dofs
    out = []
    if "warp-cg" in solvers:
        out += [("warp-cg", "block-jacobi", "-", g, None) for g in (False, True)]
        if dense:
            out += [("warp-cg", "rotated-rest-inverse", "gemv", g, None) for g in (False, True)]
            out += [("warp-cg", "rotated-rest-inverse", "packed", True, None)]
    if "fused-cg" in solvers:
        for f in fused:
            out += [("fused-cg", "block-jacobi", "-", True, f)]
            if dense:
                out += [("fused-cg", "rotated-rest-inverse", p, True, f) for p in ("gemv", "packed")]
            out += [("fused-cg", "rotated-two-level", f"k={k}", True, f) for k in two_level]
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--dtypes", nargs="*", default=["float64", "float32"])
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--tol", type=float, default=1e-6, help="relative CG tolerance")
    ap.add_argument("--sizes", nargs="*", default=["1k-tets", "700", "1550", "20k-tets"], choices=list(RESOLUTIONS))
    ap.add_argument("--batches", type=int, nargs="*", default=[1, 16])
    ap.add_argument("--batch-meshes", nargs="*", default=["700", "1550"], choices=["700", "1550"])
    ap.add_argument("--dense-max-dofs", type=int, default=12000,
                    help="one robot: the largest robot (DOFs) given the dense rotated rest inverse")
    ap.add_argument("--products", nargs="*", default=["gemv", "packed", "gemm"],
                    choices=["gemv", "packed", "gemm", "hodlr", "blas"],
                    help="the batches' dense preconditioner products compared on CUDA (hodlr, blas: "
                         "warpsoft.solvers.experimental HODLRRestInverse, BlasRestInverse; blas's variants: --blas)")
    ap.add_argument("--cpu-batch-variants", action="store_true",
                    help="on the CPU, time the batches' Warp-solver variants (--solvers, --products, ...) as on "
                         "CUDA, instead of the CPU default solver (Warp's CPU kernels run on one core)")
    ap.add_argument("--blas", nargs="*", default=["float64:auto"],
                    help="the blas product's variants compared, as storage[:backend] (storage: float32 or "
                         "float64, the stored inverse's type and the GEMM's; backend: "
                         "warpsoft.solvers.experimental.blas.BLAS_BACKENDS, default auto)")
    ap.add_argument("--single-products", nargs="*", default=["-", "gemv", "packed"], choices=["-", "gemv", "packed"],
                    help="one robot on CUDA: the preconditioners compared ('-': block Jacobi; gemv, packed: the "
                         "rotated rest inverse's products); --two-level adds the two-level ones")
    ap.add_argument("--initial-guess", nargs="*", default=["auto"],
                    help="the CG's initial guesses compared (the solver's guess: auto, zero, previous, linear, "
                         "quadratic, projection; projection:K keeps the last K solutions, ProjectionGuess(K); "
                         "on the CPU the batches take the first)")
    ap.add_argument("--warmup", type=int, default=3,
                    help="untimed steps before the timed ones (at least 3); the projection's history fills with "
                         "them, so a long warm-up times the steps of a long run")
    ap.add_argument("--single-storage", nargs="*", default=["float32"], choices=["float32", "float64"],
                    help="one robot on CUDA: the dense inverse's storage types compared (gemv and packed)")
    ap.add_argument("--packed-block", type=int, default=None,
                    help="one robot on CUDA: the packed product's block size (RotatedRestInverse packed_block; "
                         "default 32)")
    ap.add_argument("--packed-x", nargs="*", default=["global"], choices=["global", "shared"],
                    help="one robot on CUDA: where the packed product reads its x segments from, compared "
                         "(shared: warpsoft.solvers.experimental.StagedPackedRestInverse stage_x)")
    ap.add_argument("--gemm", nargs="*", default=["64x64x32:128"],
                    help="the batches' gemm products compared, as robotsxDOFsxinner:threads[:storage][:hT] "
                         "(storage: float32 or float64, default the state's type; hT: the hodlr product's most "
                         "inner tiles per thread block, HODLRRestInverse max_k_tiles, 0 for no split, such a "
                         "spec serving hodlr only)")
    ap.add_argument("--assembly", nargs="*", default=["atomic"], choices=["atomic", "gather"],
                    help="how the step matrix's blocks are summed, compared (gather: "
                         "warpsoft.solvers.experimental.GatherAssembly)")
    ap.add_argument("--two-level", type=int, nargs="*", default=[],
                    help="also the experimental RotatedTwoLevel preconditioner with these coarse_modes (fused-cg)")
    ap.add_argument("--solvers", nargs="*", default=["fused-cg", "warp-cg"], choices=["fused-cg", "warp-cg"],
                    help="the CG implementations compared on CUDA")
    ap.add_argument("--unroll", type=int, nargs="*", default=[2],
                    help="fused-cg: iterations per test of the device loop's condition, compared (single robot); "
                         "the batches use the first")
    ap.add_argument("--cg-matvec", nargs="*", default=["rows"], choices=["rows", "blocks", "upper"],
                    help="fused-cg: its matrix product, a thread per node, per nonzero block or per block on or above "
                         "the diagonal (upper: warpsoft.solvers.experimental.FusedCGUpper) (one robot: with each "
                         "--unroll and --cg-block-dim; batches: each)")
    ap.add_argument("--cg-block-dim", type=int, nargs="*", default=[256],
                    help="fused-cg: threads per block of its vector kernels (single robot)")
    ap.add_argument("--max-iterations", type=int, default=20000,
                    help="CG iteration cap per solve (a solve that reaches it is counted as unconverged)")
    ap.add_argument("--json", default=None, help="write every row here too")
    ap.add_argument("--equilibrium-cache", default=None,
                    help="folder of the trunks' static equilibria (read if there, else solved and written)")
    a = ap.parse_args(argv)
    try:
        guesses = {spec: guess_spec(spec) for spec in a.initial_guess}
        gemm_specs(a.gemm, "float64")
        blas_specs(a.blas)
    except ValueError as e:
        ap.error(str(e))
    fused = list(itertools.product(a.unroll, a.cg_matvec, a.cg_block_dim))
    dev = wp.get_device(a.device)
    bw = None if dev.is_cpu else copy_bandwidth(dev)
    rows = []
    print(f"# {time.strftime('%Y-%m-%d')}, device {dev.name} ({a.device}), warp {wp.__version__}, CG tol {a.tol:g}, "
          f"median of {a.steps} steps" + (f", copy bandwidth {bw / 1e9:.0f} GB/s" if bw else ""), flush=True)
    print("| trunk | nodes | tets | dtype | solver | preconditioner | product | graph | fused (unroll matvec block) "
          "| initial guess | ms/step | CG it/step | unconverged | ms per CG it | floor per CG it [ms] |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for key in a.sizes:
        robot = robot_for(key)
        q_eq = equilibrium_positions(robot, key, a.equilibrium_cache)
        u = np.full(robot.num_cables, 0.05)
        for dtype in a.dtypes:
            for (solver, pre, product, graph, f), guess, storage, px, assembly in itertools.product(
                    variants(a.device, 3 * robot.num_nodes, a.dense_max_dofs, a.solvers, fused, a.two_level),
                    a.initial_guess, a.single_storage, a.packed_x, a.assembly):
                if px != a.packed_x[0] and product != "packed":
                    continue  # where x is read from matters to the packed product only
                if product in ("-", "gemv", "packed") and product not in a.single_products and solver != "scipy-lagged-lu":
                    continue
                if storage != a.single_storage[0] and product not in ("gemv", "packed"):
                    continue  # the storage types matter to the dense products only
                if dev.is_cpu:
                    linear = LaggedLU(tol=a.tol)
                else:
                    if pre == "block-jacobi":
                        P = BlockJacobi()
                    elif pre == "rotated-two-level":
                        P = RotatedTwoLevel(coarse_modes=int(product[2:]))
                    else:
                        popts = dict(storage=storage)
                        if product == "packed" and a.packed_block is not None:
                            popts.update(packed_block=a.packed_block)
                        P = (StagedPackedRestInverse(stage_x=True, **popts) if product == "packed" and px == "shared"
                             else RotatedRestInverse(product=product, **popts))
                    linear = linear_solver(solver, P, a.tol, a.max_iterations, guesses[guess], f)
                fcfg = "-" if f is None else " ".join(map(str, f))
                if product in ("gemv", "packed"):
                    block = f", {a.packed_block}x{a.packed_block} blocks" if product == "packed" and a.packed_block else ""
                    block += ", x staged" if product == "packed" and px == "shared" else ""
                    product = f"{product} ({storage}{block})"
                if assembly != "atomic":
                    product = f"{product}, {assembly} assembly"
                sim = ws.Simulator(robot, dt=0.01, device=a.device, dtype=dtype, linear_solver=linear,
                                   assembly=assembly_of(assembly), graph=None if dev.is_cpu else graph,
                                   initial_positions=q_eq)
                guess_label = "-" if sim.solver.linear.guess is None else guess  # the direct and lagged-LU solves take none
                got = try_measure(sim, u, a.steps, f"~{key} {dtype} {solver} {pre} {product} graph={graph} "
                                                   f"fused={fcfg} guess={guess}", a.warmup)
                if got is None:
                    continue
                ms, its, failed = got
                floor = None if bw is None else 1e3 * cg_iteration_bytes(sim.solver) / bw
                row = dict(part="single", trunk=key, nodes=robot.num_nodes, tets=robot.mesh.num_tets, dtype=dtype,
                           solver=solver, preconditioner=pre, product=product, graph=graph, fused=fcfg,
                           initial_guess=guess_label, ms_per_step=ms,
                           cg_its_per_step=its, unconverged=failed,
                           ms_per_cg_it=ms / its if its else None, floor_ms_per_cg_it=floor)
                rows.append(row)
                print(f"| ~{key} | {row['nodes']} | {row['tets']} | {dtype} | {solver} | {pre} | {product} | {graph} | "
                      f"{fcfg} | {guess_label} | "
                      f"{ms:.3f} | {its:.1f} | {failed} | "
                      f"{'-' if not its else f'{ms / its:.4f}'} | {'-' if floor is None else f'{floor:.4f}'} |",
                      flush=True)
                del sim
    print("\n| trunk | dtype | B | nodes in batch | solver | preconditioner | product | initial guess | ms/step "
          "| robot-steps/s | CG it/step | unconverged | ms per CG it | floor per CG it [ms] |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for key in a.batch_meshes:
        robot = robot_for(key)
        q_eq = equilibrium_positions(robot, key, a.equilibrium_cache)  # every robot starts there
        for B in a.batches:
            joined, layout = batch([robot] * B)
            rng = np.random.default_rng(B)
            u = rng.uniform(0.0, 0.1, joined.num_cables)
            for dtype in a.dtypes:
                # gemm: the stored inverse in the state's type unless a --gemm variant says otherwise
                # fused-cg once per --cg-matvec (a thread per node row, per nonzero block: coalesced reads, or per upper block)
                matvecs = lambda solver: a.cg_matvec if solver == "fused-cg" else ["rows"]
                cpu_default = dev.is_cpu and not a.cpu_batch_variants
                configs = [(None, None, None, None, {}, "rows", a.initial_guess[0], "atomic")] if cpu_default else [
                    (solver, "rotated-rest-inverse", p, storage, g, mv, guess, asm)
                    for asm in a.assembly for guess in a.initial_guess
                    for solver in a.solvers for mv in matvecs(solver) for p in a.products
                    for storage, g in (gemm_specs(a.gemm, dtype) if p in ("gemm", "hodlr")
                                       else blas_specs(a.blas) if p == "blas" else [("float32", {})])
                    if p == "hodlr" or "max_k_tiles" not in g] + [
                    (solver, "rotated-two-level", k, None, {}, mv, guess, asm) for asm in a.assembly
                    for guess in a.initial_guess for solver in a.solvers for mv in matvecs(solver)
                    for k in a.two_level]
                print(f"[{time.strftime('%H:%M:%S')}] building ~{key} x {B} {dtype}", file=sys.stderr, flush=True)
                sim = None
                for solver, pre, product, storage, pre_opts, mv, guess, asm in configs:
                    if solver is None:
                        linear = LaggedLU(tol=a.tol)
                    else:
                        if pre == "rotated-two-level":  # "product": its coarse_modes
                            P = RotatedTwoLevel(coarse_modes=product)
                        else:
                            opts = dict(pre_opts)
                            if product == "gemm":
                                opts.pop("max_k_tiles", None)
                            P = rest_inverse(product, storage, opts)
                        linear = linear_solver(solver, P, a.tol, a.max_iterations, guesses[guess],
                                               (a.unroll[0], mv, 256))
                    if sim is None:
                        sim = ws.Simulator(joined, dt=0.01, device=a.device, dtype=dtype, linear_solver=linear,
                                           assembly=assembly_of(asm), initial_positions=layout.join([q_eq] * B))
                    else:
                        # the same simulator (model, batch) with another solver: new preconditioner, captures
                        sim.configure_solver(linear_solver=linear, assembly=assembly_of(asm))
                        sim.reset(positions=layout.join([q_eq] * B))
                    got = try_measure(sim, u, a.steps,
                                      f"~{key} {dtype} B={B} {solver} {mv} {product} {pre_opts} {guess} {asm}", a.warmup)
                    if got is None:
                        continue
                    ms, its, failed = got
                    floor = None if bw is None else 1e3 * cg_iteration_bytes(sim.solver) / bw
                    P = sim.solver.preconditioner
                    pre = P.name if P else sim.solver.linear_solver
                    product = getattr(P, "product", None) or (f"k={P.coarse_modes}" if hasattr(P, "coarse_modes") else "-")
                    if product in ("gemm", "hodlr"):
                        form = (f", {P.hodlr_levels} levels, tol {P.hodlr_tol:g}, rank <= {P.hodlr_form.max_rank()}, "
                                f"<= {P.hodlr_max_k_tiles or 'all'} k-tiles per block"
                                if product == "hodlr" else "")
                        product = f"{product} ({'x'.join(map(str, P.tile))}/{P.block_dim}, {P.storage}{form})"
                    if product == "blas":
                        product = f"blas ({P.blas.backend}, {P.storage})"
                    assembly = "atomic" if sim.solver.assembly is None else sim.solver.assembly.name
                    if assembly != "atomic":
                        product = f"{product}, {assembly} assembly"
                    guess = guess_text(sim)
                    matvec = getattr(sim.solver.linear, "matvec", None)
                    row = dict(part="batch", trunk=key, dtype=dtype, B=B, nodes=joined.num_nodes,
                               solver=sim.solver.linear_solver, cg_matvec=matvec, preconditioner=pre,
                               product=product, storage=storage, graph=sim.graph, initial_guess=guess,
                               assembly=assembly,
                               ms_per_step=ms,
                               robot_steps_per_s=1e3 * B / ms, cg_its_per_step=its, unconverged=failed,
                               ms_per_cg_it=ms / its if its else None, floor_ms_per_cg_it=floor)
                    rows.append(row)
                    name = sim.solver.linear_solver
                    name += f" ({matvec})" if matvec is not None else ""
                    print(f"| ~{key} | {dtype} | {B} | {joined.num_nodes} | {name} | {pre} | {product} | "
                          f"{guess} | {ms:.3f} | "
                          f"{1e3 * B / ms:.0f} | {its:.1f} | {failed} | {'-' if not its else f'{ms / its:.4f}'} | "
                          f"{'-' if floor is None else f'{floor:.4f}'} |", flush=True)
                del sim
    if a.json:
        with open(a.json, "w") as f:
            json.dump(dict(date=time.strftime("%Y-%m-%d"), device=dev.name, warp=wp.__version__, tol=a.tol,
                           copy_bandwidth_GBps=None if bw is None else bw / 1e9, rows=rows), f, indent=1)


if __name__ == "__main__":
    main()
