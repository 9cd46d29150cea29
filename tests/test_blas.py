"""warpsoft.solvers.experimental.blas: the library GEMM on Warp arrays, against numpy's product of copies of the same
data; on CUDA also inside a captured graph, replayed after its inputs change; the column-major
arguments handed to cuBLAS, against a numpy model of cuBLAS's GEMM (its documented semantics,
independent of the code under test)."""
import numpy as np
import pytest
import warp as wp

from warpsoft.solvers.experimental.blas import RowsTimesMatrix, colmajor_gemm_args
from warpsoft.errors import ModelError


@wp.kernel
def clear_flag(flag: wp.array(dtype=wp.int32)):
    flag[0] = 0


def device_backends(device):
    """The backends that serve `device` and load here (numpy on the CPU; on CUDA those of cublas,
    cupy and torch that load: the GPU machines have all three)."""
    if wp.get_device(device).is_cpu:
        return ["numpy"]
    out = []
    for backend in ("cublas", "cupy", "torch"):
        try:
            x, P, y = (wp.zeros((1, 1), dtype=wp.float64, device=device) for _ in range(3))
            RowsTimesMatrix(x, P, y, backend=backend)
            out.append(backend)
        except ModelError:  # the library is not installed here
            continue
    return out


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_rows_times_matrix_matches_numpy_in_place(device, dtype):
    """Each backend serving the device: y = x P overwritten (not added to), read from the arrays'
    memory at each call (not a copy made at construction); on CUDA also captured in a graph inside a
    conditional node's body (wp.capture_while, as the fused CG runs it), replayed."""
    backends = device_backends(device)
    assert backends, f"no BLAS backend serves {device}"
    rng = np.random.default_rng(7)
    rtol = 1e-12 if dtype == "float64" else 1e-5
    for backend in backends:
        X, P = rng.standard_normal((5, 13)).astype(dtype), rng.standard_normal((13, 11)).astype(dtype)
        x, p = wp.array(X, device=device), wp.array(P, device=device)
        y = wp.full((5, 11), 7.0, dtype=x.dtype, device=device)
        f = RowsTimesMatrix(x, p, y, backend=backend)
        assert f.backend == backend
        f()
        bound = np.abs(X.astype(float)) @ np.abs(P.astype(float))  # the forward-error bound's scale
        assert np.all(np.abs(y.numpy() - X.astype(float) @ P.astype(float)) <= rtol * bound), backend
        X2 = rng.standard_normal((5, 13)).astype(dtype)
        x.assign(X2)
        y.fill_(7.0)
        flag = wp.ones(1, dtype=wp.int32, device=device)

        def body():
            f()
            wp.launch(clear_flag, 1, inputs=[flag], device=device)
        if wp.get_device(device).is_cuda:
            with wp.ScopedCapture(device) as capture:
                wp.capture_while(flag, body)
            wp.capture_launch(capture.graph)
        else:
            wp.capture_while(flag, body)
        bound2 = np.abs(X2.astype(float)) @ np.abs(P.astype(float))
        assert np.all(np.abs(y.numpy() - X2.astype(float) @ P.astype(float)) <= rtol * bound2), backend


def test_rows_times_matrix_says_what_does_not_fit():
    a = wp.zeros((4, 3), dtype=wp.float64, device="cpu")
    b = wp.zeros((3, 2), dtype=wp.float64, device="cpu")
    c = wp.zeros((4, 2), dtype=wp.float64, device="cpu")
    with pytest.raises(ModelError, match=r"shapes do not chain: x \(4, 3\), P \(4, 3\)"):
        RowsTimesMatrix(a, a, c)
    with pytest.raises(ModelError, match="all be float32 or all float64; got float64, float64, float32"):
        RowsTimesMatrix(a, b, wp.zeros((4, 2), dtype=wp.float32, device="cpu"))
    with pytest.raises(ModelError, match="contiguous 2-D array; got shape"):
        RowsTimesMatrix(a, b, wp.zeros(8, dtype=wp.float64, device="cpu"))
    with pytest.raises(ModelError, match="must not be x or P"):
        RowsTimesMatrix(a, wp.zeros((3, 3), dtype=wp.float64, device="cpu"), a)
    with pytest.raises(ModelError, match="'cublas' does not serve cpu arrays"):
        RowsTimesMatrix(a, b, c, backend="cublas")
    with pytest.raises(ModelError, match="'cupy' does not serve cpu arrays"):
        RowsTimesMatrix(a, b, c, backend="cupy")
    with pytest.raises(ModelError, match="blas backend must be one of"):
        RowsTimesMatrix(a, b, c, backend="mkl")
    assert RowsTimesMatrix(a, b, c).backend == "numpy"


def colmajor_gemm(m, n, k, A, lda, B, ldb, C, ldc):
    """cuBLAS's C = A B (no transposes) on flat buffers: element (i, j) of a matrix with leading
    dimension ld is buffer[i + j ld]; C's buffer is overwritten where the product lands."""
    Am = A[:lda * k].reshape(k, lda).T[:m]
    Bm = B[:ldb * n].reshape(n, ldb).T[:k]
    Cm = C[:ldc * n].reshape(n, ldc).T  # a view: writing it writes the buffer
    Cm[:m] = Am @ Bm


@pytest.mark.parametrize("rows, inner, cols", [(5, 13, 11), (1, 7, 7), (64, 9, 3)])
def test_colmajor_arguments_compute_the_row_major_product(rows, inner, cols):
    rng = np.random.default_rng(rows)
    X, P = rng.standard_normal((rows, inner)), rng.standard_normal((inner, cols))
    buffers = {"X": X.ravel(), "P": P.ravel(), "Y": np.zeros(rows * cols)}
    a = colmajor_gemm_args(rows, inner, cols)
    colmajor_gemm(a["m"], a["n"], a["k"], buffers[a["A"]], a["lda"], buffers[a["B"]], a["ldb"],
                  buffers[a["C"]], a["ldc"])
    np.testing.assert_allclose(buffers["Y"].reshape(rows, cols), X @ P, rtol=1e-12, atol=1e-12)


def test_a_libcublas_path_that_does_not_load_is_named(monkeypatch, tmp_path):
    from warpsoft.solvers.experimental.blas import load_libcublas

    monkeypatch.setenv("WARPSOFT_LIBCUBLAS", str(tmp_path / "libcublas.so.99"))
    with pytest.raises(ModelError, match=r"WARPSOFT_LIBCUBLAS=.*libcublas\.so\.99 does not load"):
        load_libcublas()


def test_a_backend_library_that_does_not_import_says_how_to_install_it():
    from warpsoft.solvers.experimental.blas import _import

    with pytest.raises(ModelError, match="needs no_such_blas_module, which does not import here.*: pip install it"):
        _import("no_such_blas_module", "pip install it")
