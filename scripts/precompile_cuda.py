"""Compile the CUDA kernels of the GPU runs here, on a machine with no GPU, into a Warp kernel cache
to carry to the GPU machine (so that its device time goes on measuring, not on compiling: each tile
shape of the batch's gemm product takes ~40 s to compile on an H100, BENCHMARKS.md).

Warp names a compiled module by a hash of its kernels and options, including the threads per block
it is launched with, and looks for `<cache>/<version>/wp_<module>_<hash>/<...>.sm<arch>.cubin`
before compiling. This script builds, on the CPU, the same solvers that `scripts/device_session.sh`
runs on CUDA (the batch of 700-node trunks with each dense product, assembly and matrix product of
its plans, the breakdown's variants, the one-robot fused CG), records every kernel launched and the
threads per block it would get on CUDA, and compiles each such module for `--arch` with NVRTC,
which Warp's wheel carries (`warp.compile_aot_module`). The CPU run launches the per-node kernels
with one thread per block (Warp's CPU backend); on CUDA they get `--cpu-launch-block-dims`
(the fused CG's and the projection guess's 256 by default).

Output format: a CUDA driver older than Warp's toolkit (the lent H100s: driver CUDA 13.0, Warp
1.20.1's toolkit 13.4) makes Warp load CUBIN for the device's own arch, which is what is compiled
here (sm_90 for H100 and H200). Whether the cache is hit shows in Warp's module-load lines on the
GPU machine ("(cached)" against "(compiled)").

    python scripts/precompile_cuda.py --cache /tmp/kcache --out .gpu/kcache.tar.xz --equilibrium-cache .gpu/eq
"""
from __future__ import annotations

import argparse
import os
import pathlib
import subprocess
import sys
import time

import numpy as np
import warp as wp

import warpsoft as ws
from warpsoft.batch import batch

import bench_cg_breakdown
from bench_gpu import equilibrium_positions, gemm_options, robot_for


# the test files of device_session.sh's "tests" plan (its tests(): keep the two lists the same)
TEST_FILES = ["tests/test_hodlr.py", "tests/test_assembly.py", "tests/test_preconditioner.py", "tests/test_fem.py",
              "tests/test_cable.py", "tests/test_dynamics.py", "tests/test_feedback.py", "tests/test_fused_cg.py",
              "tests/test_blas.py"]


class LaunchRecorder:
    """Wraps wp.launch and wp.launch_tiled; keeps (module, block_dim argument) of each launch."""

    def __init__(self):
        self.launches = set()
        self._saved = None

    def __enter__(self):
        self._saved = (wp.launch, wp.launch_tiled)
        launch, launch_tiled = self._saved

        def rec(kernel, kw):
            self.launches.add((kernel.module, kw.get("block_dim")))

        def launch_rec(kernel, *args, **kw):
            rec(kernel, kw)
            return launch(kernel, *args, **kw)

        def launch_tiled_rec(kernel, *args, **kw):
            rec(kernel, kw)
            return launch_tiled(kernel, *args, **kw)

        wp.launch, wp.launch_tiled = launch_rec, launch_tiled_rec
        return self

    def __exit__(self, *exc):
        wp.launch, wp.launch_tiled = self._saved


def cuda_block_dims(module, recorded, cpu_launch_block_dims):
    """The threads per block `module` gets on CUDA for a CPU launch that passed `recorded`."""
    if recorded is None:
        return [module.options["block_dim"]]
    if recorded == 1:  # our per-node kernels launch one thread per block on the CPU
        return list(cpu_launch_block_dims)
    return [recorded]


def step_both_ways(sim, u):
    """A host-checked step, then a device-side one (the CUDA graph's: its CG counts on the device)."""
    sim.step(u)
    s_in, s_out = sim._states
    sim.solver.step(s_in, s_out, sim.control, sim.dt, device_side=True)


def stage_batch(a, robot, q_eq, dtype, specs, products, assemblies, matvecs, history=8):
    """The batch configurations of device_session.sh's bench_gpu calls, one step each on the CPU
    (`history`: the projected guess's guess_history, whose kernels depend on it)."""
    joined, layout = batch([robot] * a.robots)
    u = np.random.default_rng(0).uniform(0.0, 0.1, joined.num_cables)
    q0 = layout.join([q_eq] * a.robots)
    sim = ws.Simulator(joined, dt=0.01, device="cpu", dtype=dtype, tol=1e-6, linear_solver="fused-cg",
                       preconditioner="rotated-rest-inverse", initial_guess="projection", initial_positions=q0)
    for asm in assemblies:
        for mv in matvecs:
            for product in products:
                for storage, opts in gemm_options(specs, dtype):
                    if product != "hodlr" and "hodlr_max_k_tiles" in opts:
                        continue
                    sim.configure_solver(linear_solver="fused-cg", preconditioner="rotated-rest-inverse",
                                         preconditioner_product=product, preconditioner_storage=storage,
                                         preconditioner_options=opts, cg_matvec=mv, initial_guess="projection",
                                         guess_history=history, assembly=asm)
                    sim.reset(positions=q0)
                    step_both_ways(sim, u)
                    print(f"[{time.strftime('%H:%M:%S')}] staged batch {dtype} {product} {storage} {opts} {asm} {mv}",
                          file=sys.stderr, flush=True)


def stage_single(robot, q_eq, dtype):
    """One robot with the fused CG and block Jacobi (the large trunks' runs use the same kernels)."""
    sim = ws.Simulator(robot, dt=0.01, device="cpu", dtype=dtype, tol=1e-6, linear_solver="fused-cg",
                       preconditioner="block-jacobi", initial_guess="projection", initial_positions=q_eq)
    step_both_ways(sim, np.full(robot.num_cables, 0.05))


def stage_large(robot, q_eq, rec):
    """One robot with the large trunks' other preconditioners in device_session.sh's tests plan
    (bench_gpu --single-products packed --two-level 64, float64): the packed rotated rest inverse
    and the two-level preconditioner with 64 coarse modes; their kernels do not depend on the size.
    The two-level one's row_dot runs one thread per block on the CPU and its own block_dim on CUDA
    (not the per-node kernels' 256), so that launch is added to `rec` by hand."""
    for pre, opts in (("rotated-rest-inverse", dict(preconditioner_product="packed")),
                      ("rotated-two-level", dict(coarse_modes=64))):
        sim = ws.Simulator(robot, dt=0.01, device="cpu", dtype="float64", tol=1e-6, linear_solver="fused-cg",
                           preconditioner=pre, initial_guess="projection", initial_positions=q_eq, **opts)
        step_both_ways(sim, np.full(robot.num_cables, 0.05))
        P = sim.solver.preconditioner
        if getattr(P, "restrict_by_rows", False):
            rec.launches.add((P.row_dot.module, P.block_dim))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--arch", type=int, default=90, help="CUDA compute capability (90: H100, H200)")
    ap.add_argument("--cache", required=True, help="the Warp kernel cache folder to fill (WARP_CACHE_PATH there)")
    ap.add_argument("--out", default=None, help="write the cache here as a .tar.xz (device_session.sh's kcache)")
    ap.add_argument("--robots", type=int, default=64,
                    help="robots in the staged batch (the gemm product needs 64; the kernels do not depend on it)")
    ap.add_argument("--cpu-launch-block-dims", type=int, nargs="*", default=[256])
    ap.add_argument("--plans", nargs="*", default=["batch", "breakdown", "single"],
                    choices=["batch", "breakdown", "single", "large", "tests"],
                    help="large: one robot with the packed rest inverse and the two-level preconditioner; "
                         "tests: the CPU cases of device_session.sh's test files (their CUDA cases compile "
                         "the same kernels, with one thread per block mapped as above)")
    ap.add_argument("--equilibrium-cache", default=None)
    a = ap.parse_args(argv)
    wp.config.kernel_cache_dir = a.cache
    wp.init()
    if not pathlib.Path(wp.config.kernel_cache_dir).is_relative_to(os.path.realpath(a.cache)):
        sys.exit(f"Warp was initialised before --cache could be set (its cache: {wp.config.kernel_cache_dir})")
    robot = robot_for("700")
    q_eq = equilibrium_positions(robot, "700", a.equilibrium_cache)
    spec64 = ["64x64x32:128:float32", "64x64x32:128:float32:h0"]
    t0 = time.perf_counter()
    with LaunchRecorder() as rec:
        if "batch" in a.plans:
            stage_batch(a, robot, q_eq, "float64", spec64, ["hodlr", "gemm"], ["atomic"], ["rows"])
            stage_batch(a, robot, q_eq, "float64", spec64[:1], ["hodlr", "gemm"], ["gather"], ["rows", "upper"])
            stage_batch(a, robot, q_eq, "float32", ["64x64x32:128"], ["hodlr", "gemm"], ["gather"], ["rows"])
            stage_batch(a, robot, q_eq, "float64", spec64[:1], ["gemm"], ["atomic"], ["rows"], history=16)
        if "breakdown" in a.plans:
            bench_cg_breakdown.main(["--device", "cpu", "--size", "700", "--batch", str(a.robots), "--reps", "1",
                                     "--steps", "1", "--block-dims", "256", "--dtype", "float64",
                                     "--compare-products", "gemm", "hodlr", "--hodlr-max-k-tiles", "8", "0",
                                     "--assembly", "atomic", "gather", "--packed"]
                                    + (["--equilibrium-cache", a.equilibrium_cache] if a.equilibrium_cache else []))
        if "single" in a.plans:
            for dtype in ("float64", "float32"):
                stage_single(robot, q_eq, dtype)
        if "large" in a.plans:
            stage_large(robot, q_eq, rec)
        if "tests" in a.plans:
            import pytest

            pytest.main(["-q", "-p", "no:cacheprovider", "-k", "cpu", *TEST_FILES])
    print(f"[{time.strftime('%H:%M:%S')}] staged in {time.perf_counter() - t0:.0f} s; "
          f"{len(rec.launches)} (module, block_dim) launches", file=sys.stderr, flush=True)
    todo = sorted({(m.name, bd): m for m, rb in rec.launches
                   for bd in cuda_block_dims(m, rb, a.cpu_launch_block_dims)}.items())
    print("| module | threads per block | compile [s] |")
    print("| --- | --- | --- |")
    for (name, bd), m in todo:
        saved = m.options["block_dim"]
        m.options["block_dim"] = bd
        t = time.perf_counter()
        try:
            wp.compile_aot_module(m, arch=a.arch, use_ptx=False)
        finally:
            m.options["block_dim"] = saved
        print(f"| {name} | {bd} | {time.perf_counter() - t:.1f} |", flush=True)
    if a.out:
        write_cache(a.cache, a.out)


def write_cache(cache, out):
    """`cache`'s CUDA modules (the folders holding a .cubin) as a .tar.xz at `out`; the CPU modules
    and the cuBLASDx LTO objects the cubins were linked from are left out (the GPU run needs none)."""
    root = pathlib.Path(cache)
    folders = sorted({str(d.parent.relative_to(root)) for d in root.glob("*/wp_*/*.cubin")})
    pathlib.Path(out).parent.mkdir(parents=True, exist_ok=True)
    with open(out, "wb") as f:
        tar = subprocess.Popen(["tar", "cf", "-", "-C", cache, *folders], stdout=subprocess.PIPE)
        subprocess.run(["xz", "-T2", "-6"], stdin=tar.stdout, stdout=f, check=True)
        if tar.wait() != 0:
            sys.exit(f"tar of {cache} failed")
    print(f"wrote {out}: {len(folders)} CUDA modules, {os.path.getsize(out) / 2**20:.1f} MiB")


if __name__ == "__main__":
    main()
