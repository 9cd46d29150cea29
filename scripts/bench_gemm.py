"""Benchmark of the batched preconditioner product alone: Y = X P for X the B x n matrix of the
robots' rotated residuals R^T r (one row per robot) and P = A_0^{-1} (n x n, symmetric), the
product that costs a batch's CG iteration 2 B n^2 flops (warpsoft.solvers.preconditioners.RotatedRestInverse,
product="gemm"; kernels/preconditioner_products.py tile_gemm_kernel).

For each (state type, precision, tile, threads) variant: the median time of one product, its
rate [TFLOP/s], and its error against the float64 product of the same (rounded) inputs, as the
largest ratio |Y - Y_exact| / (|X| |P|) entry by entry (the forward-error bound's scale: float32
sums give ~n 2^-24 at worst, TF32 inputs ~2^-11). X and P are random (P symmetric positive
definite, of the trunk's size): the timing does not depend on the values. On CUDA:

    python scripts/bench_gemm.py --device cuda:0 [--robots 1024] [--dofs 2127]
        [--variants float32:default:64x64x32:128 float32:tf32:128x128x32:256 ...]

The precision "blas" times the library GEMM instead
(warpsoft.solvers.experimental.blas, product="blas": cuBLAS on CUDA, numpy's BLAS on the CPU), its third field the
backend: float64:blas:auto, float64:blas:cublas, float32:blas:cupy, float64:blas:torch.
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import warp as wp

sys.path.insert(0, __file__.rsplit("/scripts/", 1)[0])  # warpsoft from a checkout
from warpsoft.kernels.preconditioner_products import tile_gemm_kernel  # noqa: E402
from warpsoft.solvers.experimental.blas import RowsTimesMatrix  # noqa: E402

DEFAULT_VARIANTS = [  # the most telling first (each tile compiles for ~40 s on an H100)
    "float64:blas:auto", "float32:blas:auto", "float32:default:64x64x32:128", "float64:default:64x64x32:128",
    "float32:default:128x64x32:256", "float32:tf32:64x64x32:128",
]


def tile_product(kernel, X, P, Y, tile, block_dim, device):
    """Y = X P by the tile `kernel`."""
    tm, tn, tk = tile
    B, n = X.shape
    dims = [-(-B // tm), -(-n // tn)]
    args = [X, P, -(-n // tk), Y]

    def product():
        wp.launch_tiled(kernel, dim=dims, block_dim=block_dim, device=device, inputs=args)
    return product


def time_product(product, device, repeats):
    """Median seconds of one call of `product` (synchronised each time; the first, untimed, compiles)."""
    product()  # compile, load
    wp.synchronize_device(device)
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        product()
        wp.synchronize_device(device)
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def label(tile):
    return tile if isinstance(tile, str) else "x".join(map(str, tile))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--robots", type=int, default=1024, help="B, the rows of X")
    ap.add_argument("--dofs", type=int, default=2127, help="n (2127: the 709-node trunk)")
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--variants", nargs="*", default=DEFAULT_VARIANTS,
                    help="state type:precision:robotsxDOFsxinner:threads, or state type:blas:backend")
    a = ap.parse_args(argv)
    wp.init()
    dev = wp.get_device(a.device)
    B, n = a.robots, a.dofs
    rng = np.random.default_rng(0)
    X64 = rng.standard_normal((B, n))
    G = rng.standard_normal((n, n)) / np.sqrt(n)
    P64 = G @ G.T + np.eye(n)
    flops = 2.0 * B * n * n
    name = dev.name if dev.is_cuda else "cpu"
    print(f"# {name}, warp {wp.__version__}, {time.strftime('%Y-%m-%d')}: Y = X P, B = {B}, n = {n}, "
          f"{flops / 1e9:.2f} GFLOP per product, median of {a.repeats}")
    print("| state | precision | tile (robots x DOFs x inner) | threads | ms | TFLOP/s | max error / (|X| |P|) |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for spec in a.variants:
        dtype, precision, tile, *rest = spec.split(":")
        if precision != "blas" and len(rest) != 1:
            sys.exit(f"--variants {spec}: expected state type:precision:robotsxDOFsxinner:threads")
        threads = rest[0] if precision != "blas" else "-"
        tile = tile if precision == "blas" else tuple(int(t) for t in tile.split("x"))
        scalar = wp.float32 if dtype == "float32" else wp.float64
        npd = np.float32 if dtype == "float32" else np.float64
        Xr, Pr = X64.astype(npd), P64.astype(npd)
        X = wp.array(Xr, dtype=scalar, device=dev)
        P = wp.array(Pr, dtype=scalar, device=dev)
        Y = wp.zeros((B, n), dtype=scalar, device=dev)
        try:
            if precision == "blas":  # the tile field names the backend
                f = RowsTimesMatrix(X, P, Y, backend=tile)
                product, tile = f, f.backend
            else:
                kernel = tile_gemm_kernel(scalar, *tile, precision)
                product = tile_product(kernel, X, P, Y, tile, int(threads), dev)
            sec = time_product(product, dev, a.repeats)
        except Exception as e:  # noqa: BLE001 - a tile that does not compile for this card: report, go on
            print(f"| {dtype} | {precision} | {label(tile)} | {threads} | failed: "
                  f"{type(e).__name__}: {(str(e).splitlines() or [''])[0][:160]} | | |", flush=True)
            continue
        exact = Xr.astype(np.float64) @ Pr.astype(np.float64)
        scale = np.abs(Xr.astype(np.float64)) @ np.abs(Pr.astype(np.float64))
        err = float(np.max(np.abs(Y.numpy() - exact) / scale))
        print(f"| {dtype} | {precision} | {label(tile)} | {threads} | {1e3 * sec:.3f} | "
              f"{flops / sec / 1e12:.2f} | {err:.2e} |", flush=True)


if __name__ == "__main__":
    main()
