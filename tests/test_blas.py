"""warpsoft.blas: the library GEMM on Warp arrays, against numpy's product of copies of the same
data; on CUDA also inside a captured graph, replayed after its inputs change."""
import numpy as np
import pytest
import warp as wp

from warpsoft.blas import RowsTimesMatrix
from warpsoft.errors import ModelError


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_rows_times_matrix_matches_numpy_in_place(device, dtype):
    rng = np.random.default_rng(7)
    X, P = rng.standard_normal((5, 13)).astype(dtype), rng.standard_normal((13, 11)).astype(dtype)
    x, p = wp.array(X, device=device), wp.array(P, device=device)
    y = wp.full((5, 11), 7.0, dtype=x.dtype, device=device)  # overwritten, not added to
    f = RowsTimesMatrix(x, p, y)
    f()
    rtol = 1e-12 if dtype == "float64" else 1e-5
    bound = np.abs(X.astype(float)) @ np.abs(P.astype(float))  # the forward-error bound's scale
    assert np.all(np.abs(y.numpy() - X.astype(float) @ P.astype(float)) <= rtol * bound)
    X2 = rng.standard_normal((5, 13)).astype(dtype)
    x.assign(X2)  # the call reads the arrays' memory, not a copy made at construction
    if wp.get_device(device).is_cuda:
        with wp.ScopedCapture(device) as capture:
            f()
        wp.capture_launch(capture.graph)
    else:
        f()
    assert np.all(np.abs(y.numpy() - X2.astype(float) @ P.astype(float))
                  <= rtol * np.abs(X2.astype(float)) @ np.abs(P.astype(float)))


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
    with pytest.raises(ModelError, match="'cupy' does not serve cpu arrays"):
        RowsTimesMatrix(a, b, c, backend="cupy")
    with pytest.raises(ModelError, match="blas backend must be one of"):
        RowsTimesMatrix(a, b, c, backend="mkl")
    assert RowsTimesMatrix(a, b, c).backend == "numpy"
