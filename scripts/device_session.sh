#!/usr/bin/env bash
# The GPU figures still owed to issue 6, as one script for the device tool's second call (the
# first copies the first warp-lang part; see scripts/device_wheel_parts.sh). Run it on the GPU
# machine from the repository root:
#
#   call 1 (carry .whlparts/xa):  mkdir -p /tmp/wp && cp .whlparts/xa/* /tmp/wp/
#   call 2 at once (carry .whlparts/xb .whlparts/small .gpu .shared):
#       cp .whlparts/xb/* /tmp/wp/ && bash scripts/device_session.sh full     # or short, last, tests
#
# Here, before: `bash scripts/device_prepare.sh` builds all of what follows that is missing. Or by
# hand: `bash scripts/device_wheel_parts.sh`; the trunks' equilibria in .gpu/eq (any bench
# with --equilibrium-cache .gpu/eq solves them once, 8 min on this CPU); the shared trunk mesh in
# .shared/meshes (cp -r ../shared/meshes/softrobots-trunk .shared/meshes/). The Warp kernel cache
# comes back as $OUT/kcache.tar.xz: keep it as .gpu/kcache.tar.xz for the next run (no recompiles
# of unchanged kernels; each tile shape of the gemm takes ~40 s to compile on an H100). A fresh
# cache can be compiled here, with no GPU, for the plans' kernels: scripts/precompile_cuda.py
# --cache DIR --out .gpu/kcache.tar.xz (sm_90 CUBIN, what Warp loads on the lent H100s and H200s).
#
# Plans, each ending well inside a 600 s call (T* override the timeouts, in seconds):
#   full   the 20k and 100k-tet trunks (the scaling target), the library GEMM (cuBLAS) against the tile
#          product, alone and in the batch, the batch's products (hodlr, gemm;
#          split and unsplit), each launch alone, the gather assembly and the upper matvec end to
#          end, the float32 batch
#   short  the large trunks, the library GEMM, the batch's products, each launch alone
#   blas   the library GEMM alone (cuBLAS by ctypes, through CuPy and through PyTorch, against the tile
#          product), ~2 minutes
#   last   the batch's two products end to end, each launch alone
#   large  the large trunks alone (the scaling target), for a call of ~2 minutes
#   mini   the large trunks, then the 1024-robot batch with cuBLAS against the tile product and the
#          library's captured tests, for a call of ~4 minutes when little device time is left
#   tests  the device-parametrised tests never run on a GPU, then on the large trunks block Jacobi, the
#          two-level preconditioner and (20k tets: the dense inverse fits) the packed rotated rest inverse
#   all    full, then tests in the time left of a 570 s call (ALL_S overrides the 570)
set -o pipefail
plan=${1:-full}
mkdir -p /tmp/site /tmp/wcache
if [ ! -f /tmp/site/warp/__init__.py ]; then
    python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .whlparts/small/*.whl
    cat /tmp/wp/part.* | xz -d | tar xf - -C /tmp/site || { echo "warp-lang parts missing or broken: run call 1 first" >&2; exit 2; }
    if [ -f .gpu/kcache.tar.xz ]; then tar xJf .gpu/kcache.tar.xz -C /tmp/wcache; fi
fi
export PYTHONPATH=/tmp/site:$PWD:$PWD/scripts PYTHONUNBUFFERED=1 WARPSOFT_SHARED=$PWD/.shared WARP_CACHE_PATH=/tmp/wcache
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader
python3 -c "import warp; warp.init(); print('warp', warp.__version__)" || exit 2

E=.gpu/eq
B="--device cuda:0 --sizes --batches 1024 --batch-meshes 700 --solvers fused-cg --initial-guess projection --equilibrium-cache $E"
batch_products() {  # $1: steps; $2: gemm specs
    timeout "${T1:-175}" python3 scripts/bench_gpu.py $B --dtypes float64 --products hodlr gemm --gemm $2 \
        --assembly atomic --steps "$1" --json "$OUT/batch64.json" 2>&1 | tee "$OUT/batch64.log"
}
blas_tests() {  # warpsoft.blas's CUDA tests: each backend inside a captured capture_while body
    timeout "${T9:-60}" python3 -m pytest -q -p no:cacheprovider -k cuda tests/test_blas.py 2>&1 | tee "$OUT/blas_tests.log"
}
blas_batch() {  # $1: the --blas variants of the 1024-robot batch, against the tile product
    timeout "${T7:-90}" python3 scripts/bench_gpu.py $B --dtypes float64 --products blas gemm \
        --blas $1 --gemm 64x64x32:128:float32 --steps 10 --json "$OUT/blas.json" 2>&1 | tee "$OUT/blas.log"
}
blas() {  # cuBLAS (warpsoft.blas) against the tile product, alone and in the batch; processes of their own, so
    # that a CUDA graph capture the library breaks costs no other figure; first its tests
    blas_tests
    timeout "${T8:-40}" python3 scripts/bench_gemm.py --device cuda:0 --repeats 10 --variants float64:blas:cublas \
        float32:blas:cublas float64:blas:cupy float64:blas:torch float32:default:64x64x32:128 \
        float64:default:64x64x32:128 2>&1 | tee "$OUT/gemm.log"
    blas_batch "float64:cublas float32:cublas float64:cupy float64:torch"
}
breakdown() {
    timeout "${T2:-80}" python3 scripts/bench_cg_breakdown.py --device cuda:0 --size 700 --batch 1024 --reps 10 \
        --steps 3 --block-dims 256 --dtype float64 --compare-products gemm hodlr blas blas:float32 \
        --hodlr-max-k-tiles 8 0 \
        --assembly atomic gather --packed --equilibrium-cache $E 2>&1 | tee "$OUT/breakdown.log"
}
large() {  # $1: extra options
    timeout "${T3:-100}" python3 scripts/bench_gpu.py --device cuda:0 --sizes 20k-tets 100k-tets --batches \
        --dtypes float64 --solvers fused-cg --initial-guess projection --steps 3 --equilibrium-cache $E $1 \
        --json "$OUT/large${2:-}.json" 2>&1 | tee "$OUT/large${2:-}.log"
}
history() {  # the projected guess over 8 and 16 solutions, timed after 40 steps (a long run's steps)
    timeout "${T6:-45}" python3 scripts/bench_gpu.py $B --dtypes float64 --products gemm --gemm 64x64x32:128:float32 \
        --initial-guess projection:8 projection:16 --warmup 40 --steps 10 2>&1 | tee "$OUT/history.log"
}
tests() {  # $1: seconds for the tests; precompile_cuda.py's TEST_FILES are these files
    timeout "$1" python3 -m pytest -v -p no:cacheprovider -k cuda tests/test_hodlr.py tests/test_assembly.py \
        tests/test_preconditioner.py tests/test_fem.py tests/test_cable.py tests/test_dynamics.py \
        tests/test_feedback.py tests/test_fused_cg.py tests/test_blas.py 2>&1 | tee "$OUT/tests.log"
}
case "$plan" in
    full|all)
        large "--single-products -"
        blas
        batch_products 10 "64x64x32:128:float32 64x64x32:128:float32:h0"
        breakdown
        timeout "${T4:-85}" python3 scripts/bench_gpu.py $B --dtypes float64 --products hodlr gemm \
            --gemm 64x64x32:128:float32 --assembly gather --cg-matvec rows upper --steps 10 2>&1 | tee "$OUT/batch64g.log"
        timeout "${T5:-60}" python3 scripts/bench_gpu.py $B --dtypes float32 --products hodlr gemm \
            --gemm 64x64x32:128 --assembly gather --steps 10 2>&1 | tee "$OUT/batch32.log"
        history ;;&
    all)
        left=$(( ${ALL_S:-570} - SECONDS ))
        if [ "$left" -gt 60 ]; then echo "# tests in the $left s left"; tests "$left"; fi ;;
    full) ;;
    short)
        T3=${T3:-90} large "--single-products -"
        T7=${T7:-70} blas
        T1=${T1:-150} batch_products 10 "64x64x32:128:float32 64x64x32:128:float32:h0"
        T2=${T2:-75} breakdown ;;
    large)
        T3=${T3:-90} large "--single-products -" ;;
    blas)
        blas ;;
    mini)
        T3=${T3:-90} large "--single-products -"
        blas_batch "float64:cublas float32:cublas"
        T9=${T9:-50} blas_tests ;;
    last)
        T1=${T1:-110} batch_products 5 "64x64x32:128:float32"
        T2=${T2:-60} breakdown ;;
    tests)
        tests "${T1:-300}"
        T3=${T3:-200} large "--single-products - packed --dense-max-dofs 15000 --two-level 64" -twolevel ;;
    *) echo "unknown plan $plan: full, all, short, last, large, mini, blas or tests" >&2; exit 2 ;;
esac
tar cf - --exclude=./1.20.1/lto -C /tmp/wcache . | xz -T8 -6 > "$OUT/kcache.tar.xz" && ls -la "$OUT/kcache.tar.xz"
