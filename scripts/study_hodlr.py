"""Would a hierarchically compressed rest inverse (HODLR) cut the batch's dense product? A CPU study.

The rotated rest inverse's product costs a batch 2 n^2 flops per robot and CG iteration, most of
a 1024-robot step on a GPU (BENCHMARKS.md, session 7). The generated trunks number their nodes
along the trunk's axis, and A_0^{-1} couples the two halves of a slender body through a thin
cross-section, so its off-diagonal blocks are numerically of low rank. This script builds the
HODLR form of A_0^{-1} (warpsoft.hodlr with granule 1: the DOFs bisected `--levels` times in
their order, every off-diagonal block replaced by its truncated SVD at `--tol` times
||A_0^{-1}||_2), counts the multiply-adds of its product (unpadded) against the dense one's
n^2, and runs the preconditioned CG (numpy, the textbook recurrences) on a step's system of the
bent trunk with R P R^T for P exact, rounded to float32, and each HODLR form, from a zero guess
to the relative tolerance `--cg-tol`: the iterations a compressed inverse would cost.

    python scripts/study_hodlr.py [--size 700] [--levels 1 2 3 4] [--tol 1e-4 1e-6 1e-8]

With `--launch-shapes B` it prints instead the launches of the preconditioner's hodlr product
(RotatedRestInverse product="hodlr", its default levels, tolerance and 64x64x32 tiles) for a
batch of B robots, with and without the split of each piece's inner dimension
(`--max-k-tiles`): thread blocks per launch and the longest chain of tile loads one block
runs, beside the dense gemm product's single launch. Arithmetic about the launches, no timing.
"""
from __future__ import annotations

import argparse

import numpy as np
import scipy.sparse as sp

from warpsoft.hodlr import hodlr

from bench_gpu import pulled_step_system
from study_refinement import pcg


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", default="700", choices=["1k-tets", "700", "1550"])
    ap.add_argument("--levels", type=int, nargs="*", default=[1, 2, 3, 4])
    ap.add_argument("--tol", type=float, nargs="*", default=[1e-4, 1e-6, 1e-8])
    ap.add_argument("--steps", type=int, default=5, help="steps under the pull before the system is read")
    ap.add_argument("--tension", type=float, default=0.05, help="per cable [N]")
    ap.add_argument("--cg-tol", type=float, default=1e-6)
    ap.add_argument("--equilibrium-cache", default=None)
    ap.add_argument("--launch-shapes", type=int, default=None, metavar="B",
                    help="print the hodlr product's launch shapes for a batch of B robots instead")
    ap.add_argument("--max-k-tiles", type=int, nargs="*", default=[0, 8],
                    help="with --launch-shapes: the splits compared (RotatedRestInverse hodlr_max_k_tiles)")
    a = ap.parse_args(argv)
    if a.launch_shapes:
        return launch_shapes(a)
    sim, A, b = pulled_step_system(a.size, a.steps, a.tension, a.equilibrium_cache, linear_solver="fused-cg",
                                   preconditioner_storage="float64", tol=1e-10)
    robot, s = sim.robot, sim.solver
    R = sp.block_diag(list(s.preconditioner.R.numpy().astype(np.float64)), format="csr")
    P = s.preconditioner.dense().astype(np.float64)
    n = P.shape[0]
    axis = np.abs(np.corrcoef(np.arange(robot.num_nodes), robot.mesh.nodes[:, 2])[0, 1])
    print(f"# ~{a.size} trunk, {robot.num_nodes} nodes, n = {n} DOFs; |corr(node index, z)| = {axis:.2f}; "
          f"step {a.steps + 1} under {a.tension} N per cable; PCG from zero to {a.cg_tol:g}")
    print("| inverse | levels | tol | largest rank | multiply-adds / n^2 | PCG iterations |")
    print("| --- | --- | --- | --- | --- | --- |")

    def row(name, levels, tol, kmax, madds, Pt):
        _, its = pcg(A, b, lambda r: R @ (Pt @ (R.T @ r)), np.zeros_like(b), a.cg_tol, cap=2000)
        print(f"| {name} | {levels} | {tol} | {kmax} | {madds / n ** 2:.3f} | {its} |", flush=True)

    row("dense, float64", "-", "-", "-", n * n, P)
    row("dense, rounded to float32", "-", "-", "-", n * n, P.astype(np.float32).astype(np.float64))
    for levels in a.levels:
        for tol in a.tol:
            form = hodlr(P, levels=levels, tol=tol, granule=1)  # exact bisections, no tile padding
            row("HODLR", levels, f"{tol:g}", form.max_rank(), form.multiply_adds(), form.dense())


def launch_shapes(a):
    from warpsoft.preconditioner import RotatedRestInverse

    sim, _, _ = pulled_step_system(a.size, 0, a.tension, a.equilibrium_cache, linear_solver="fused-cg")
    B, n = a.launch_shapes, 3 * sim.robot.num_nodes
    print(f"# ~{a.size} trunk, n = {n} DOFs, a batch of {B} robots, 64x64x32 tiles: thread blocks per launch "
          f"and the longest chain of tile loads (inner tiles) one block runs")
    print("| product | launch | problems | thread blocks | longest chain | multiply-adds / n^2 |")
    print("| --- | --- | --- | --- | --- | --- |")
    tm, tn, tk = 64, 64, 32
    print(f"| gemm | X P | 1 | {-(-B // tm) * -(-n // tn)} | {-(-n // tk)} | 1.000 |")
    for k in a.max_k_tiles:
        P = RotatedRestInverse(sim.solver, sim.dt, storage="float64", product="hodlr", tile=(tm, tn, tk),
                               hodlr_max_k_tiles=k)
        names = ["leaves"] + [f"level {i // 2 + 1} {'restrict' if i % 2 == 0 else 'prolong'}"
                              for i in range(len(P.hodlr_launches) - 1)]
        for name, (_, (_, _, k_tiles, _), _, width, _) in zip(names, P.hodlr_launches):
            kt = k_tiles.numpy()
            print(f"| hodlr, <= {k or 'all'} k-tiles | {name} | {len(kt)} | {-(-B // tm) * (width // tn) * len(kt)} | "
                  f"{kt.max()} | {width * kt.sum() * tk / n ** 2:.3f} |")


if __name__ == "__main__":
    main()
