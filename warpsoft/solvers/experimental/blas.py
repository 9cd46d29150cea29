"""Dense matrix products by a BLAS library, on Warp arrays in place (no copies).

The batch's rotated rest inverse multiplies B robots' rows by one shared n x n matrix each CG
iteration, Y = X P: a plain GEMM. Warp's tile product reaches 6.9 TFLOP/s in float64 and 12.8 in
float32 on an H100 for the 1024-robot batch of 709-node trunks (BENCHMARKS.md),
a tenth of the card's float64 tensor-core peak; a vendor GEMM is the well-kept alternative. On
CUDA devices the product is cuBLAS's, on the CPU numpy's BLAS. The call is enqueued on the
device's current Warp stream, so it runs in order with the kernels around it and is captured with
them in a CUDA graph (warp.ScopedCapture), also inside the fused CG's `wp.capture_while` body.

cuBLAS comes three ways (none is a dependency of warpsoft):
"cublas" calls libcublas itself (ctypes, a handle of its own with a workspace of its own, set
after every change of stream: cuBLAS then allocates nothing while a graph is captured, where a
memory-allocation node would be refused inside a conditional node's body); "cupy" and "torch" call
it through those libraries, which may allocate their workspace inside a capture. libcublas is
found by WARPSOFT_LIBCUBLAS (a path), else by its name (CUBLAS_SONAMES) on the loader's
path or already loaded, else in an nvidia-cublas wheel, else as loaded by importing CuPy or PyTorch.

No backend rounds below the arrays' type: cuBLAS's DGEMM and SGEMM are IEEE products (CuPy and
PyTorch leave TF32 off for float32 by default; a user who turns it on, CUPY_TF32=1 or
torch.backends.cuda.matmul.allow_tf32, gets 10-bit products and, on the trunk's rest inverse, can
lose the preconditioner's positive definiteness).
"""
from __future__ import annotations

import ctypes
import glob
import importlib
import importlib.util
import os
import weakref

import numpy as np
import warp as wp

from warpsoft.errors import ModelError
from warpsoft.solvers.preconditioners import RotatedRestInverse

BLAS_BACKENDS = ("auto", "cublas", "cupy", "torch", "numpy")
# the names libcublas is loaded by (Linux, then Windows), newest first
CUBLAS_SONAMES = ("libcublas.so.13", "libcublas.so.12", "libcublas.so", "cublas64_13.dll", "cublas64_12.dll")


class RowsTimesMatrix:
    """y = x P, enqueued on the device's current Warp stream by each call.

    Args:
        x: (B, n) Warp array, the rows (robots) to multiply; contiguous.
        P: (n, m) Warp array, the matrix; contiguous.
        y: (B, m) Warp array for the product, overwritten; contiguous, not x or P.
        backend: "numpy" (CPU arrays), "cublas", "cupy" or "torch" (CUDA arrays: cuBLAS, see the
            module docstring), or "auto": numpy on the CPU; on CUDA cublas where libcublas loads,
            else CuPy if it imports, else PyTorch.
        workspace_bytes: backend "cublas": the workspace it gives cuBLAS (32 MiB, cuBLAS's advice
            for Hopper).

    All three arrays share one scalar type (float32 or float64) and one device. Raises ModelError
    for arrays that do not fit, a backend that does not serve the device, or none installed.
    """

    def __init__(self, x, P, y, backend="auto", workspace_bytes=32 << 20):
        for name, a in (("x", x), ("P", P), ("y", y)):
            if a.ndim != 2 or not a.is_contiguous:
                raise ModelError(f"RowsTimesMatrix: {name} must be a contiguous 2-D array; got shape {a.shape}")
        if x.shape[1] != P.shape[0] or y.shape != (x.shape[0], P.shape[1]):
            raise ModelError(f"RowsTimesMatrix: shapes do not chain: x {x.shape}, P {P.shape}, y {y.shape} "
                             f"(need x (B, n), P (n, m), y (B, m))")
        if not (x.dtype == P.dtype == y.dtype) or x.dtype not in (wp.float32, wp.float64):
            raise ModelError(f"RowsTimesMatrix: x, P and y must all be float32 or all float64; got "
                             f"{x.dtype.__name__}, {P.dtype.__name__}, {y.dtype.__name__}")
        if not (x.device == P.device == y.device):
            raise ModelError(f"RowsTimesMatrix: x, P and y are on {x.device}, {P.device}, {y.device}; "
                             "put them on one device")
        if y.ptr in (x.ptr, P.ptr):
            raise ModelError("RowsTimesMatrix: y must not be x or P (the product is not in place)")
        self.device = wp.get_device(x.device)
        if backend not in BLAS_BACKENDS:
            raise ModelError(f"blas backend must be one of {BLAS_BACKENDS}; got {backend!r}")
        if backend == "auto":
            backend = "numpy" if self.device.is_cpu else _installed_cuda_backend()
        if (backend == "numpy") != self.device.is_cpu:
            raise ModelError(f"blas backend {backend!r} does not serve {self.device} arrays: "
                             f"{'numpy on the CPU' if self.device.is_cpu else 'cublas, cupy or torch on CUDA'}")
        self.backend = backend
        self.workspace_bytes = int(workspace_bytes)
        self.shape = (x.shape[0], x.shape[1], P.shape[1])
        self._arrays = (x, P, y)  # the Warp arrays own the memory the views below read and write
        self._call = getattr(self, f"_{backend}")(x, P, y)

    def __call__(self):
        self._call()

    def _numpy(self, x, P, y):
        xv, Pv, yv = x.numpy(), P.numpy(), y.numpy()  # views of the CPU arrays' memory

        def call():
            np.matmul(xv, Pv, out=yv)
        return call

    def _cublas(self, x, P, y):
        lib = load_libcublas()
        scalar = ctypes.c_double if x.dtype == wp.float64 else ctypes.c_float
        name = "cublasDgemm" if x.dtype == wp.float64 else "cublasSgemm"
        gemm = getattr(lib, f"{name}_v2")
        gemm.restype = ctypes.c_int
        gemm.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_int, ctypes.c_int, ctypes.c_int, ctypes.c_int,
                         ctypes.POINTER(scalar), ctypes.c_void_p, ctypes.c_int, ctypes.c_void_p, ctypes.c_int,
                         ctypes.POINTER(scalar), ctypes.c_void_p, ctypes.c_int]
        handle = ctypes.c_void_p()
        with wp.ScopedDevice(self.device):  # the handle belongs to the context current at its creation
            _cublas_check(lib.cublasCreate_v2(ctypes.byref(handle)), "cublasCreate")
        # destroyed with this object, not at exit (the CUDA context may be gone by then)
        weakref.finalize(self, lib.cublasDestroy_v2, handle).atexit = False
        self._workspace = wp.empty(self.workspace_bytes, dtype=wp.uint8, device=self.device)
        alpha, beta = scalar(1.0), scalar(0.0)  # host pointer mode: read when the call is enqueued
        a = colmajor_gemm_args(*self.shape)
        ptr = {"X": x.ptr, "P": P.ptr, "Y": y.ptr}
        args = (handle, 0, 0, a["m"], a["n"], a["k"], ctypes.byref(alpha), ptr[a["A"]], a["lda"], ptr[a["B"]],
                a["ldb"], ctypes.byref(beta), ptr[a["C"]], a["ldc"])  # 0: CUBLAS_OP_N
        bound = {"stream": None}

        def call():
            with wp.ScopedDevice(self.device):
                stream = wp.get_stream(self.device).cuda_stream
                if stream != bound["stream"]:  # cublasSetStream resets the workspace: set it again after
                    _cublas_check(lib.cublasSetStream_v2(handle, ctypes.c_void_p(stream)), "cublasSetStream")
                    _cublas_check(lib.cublasSetWorkspace_v2(handle, ctypes.c_void_p(self._workspace.ptr),
                                                            ctypes.c_size_t(self.workspace_bytes)), "cublasSetWorkspace")
                    bound["stream"] = stream
                _cublas_check(gemm(*args), name)
        return call

    def _cupy(self, x, P, y):
        cp = _import("cupy", "pip install cupy-cuda12x or cupy-cuda13x, matching the CUDA driver")

        ordinal = self.device.ordinal
        with cp.cuda.Device(ordinal):
            xv, Pv, yv = (cp.asarray(a) for a in (x, P, y))  # __cuda_array_interface__: no copies
        streams = {}

        def call():
            ptr = wp.get_stream(self.device).cuda_stream
            if ptr not in streams:
                streams[ptr] = cp.cuda.ExternalStream(ptr, ordinal)
            with cp.cuda.Device(ordinal), streams[ptr]:
                cp.matmul(xv, Pv, out=yv)
        return call

    def _torch(self, x, P, y):
        torch = _import("torch", "pip install torch")

        xv, Pv, yv = (wp.to_torch(a) for a in (x, P, y))  # no copies
        dev = torch.device("cuda", self.device.ordinal)
        streams = {}

        def call():
            ptr = wp.get_stream(self.device).cuda_stream
            if ptr not in streams:
                streams[ptr] = torch.cuda.ExternalStream(ptr, device=dev)
            with torch.cuda.stream(streams[ptr]):
                torch.mm(xv, Pv, out=yv)
        return call


def colmajor_gemm_args(rows, inner, cols):
    """The column-major GEMM (cuBLAS's C = A B, both untransposed) that computes the row-major
    Y (rows x cols) = X (rows x inner) P (inner x cols) on the same buffers: a row-major buffer read
    column-major is its transpose, so Y^T = P^T X^T, with A the buffer of P (lda = cols), B that of X
    (ldb = inner) and C that of Y (ldc = cols)."""
    return dict(m=cols, n=rows, k=inner, A="P", lda=cols, B="X", ldb=inner, C="Y", ldc=cols)


def _import(module, how):
    """The module, or ModelError saying how to install it."""
    try:
        return importlib.import_module(module)
    except ImportError as e:
        raise ModelError(f"blas backend {module!r} needs {module}, which does not import here ({e}): {how}, "
                         "or use backend 'cublas' or 'auto'") from e


def _cublas_check(status, what):
    if status != 0:
        raise ModelError(f"{what} failed with cuBLAS status {status} (see cublasStatus_t: 3 alloc failed, "
                         "7 invalid value, 13 execution failed, 14 internal error)")


def load_libcublas():
    """libcublas as a ctypes library (see the module docstring for where it is looked for);
    ModelError naming the places tried when none loads."""
    tried = []

    def by_name():
        for name in CUBLAS_SONAMES:
            try:
                return ctypes.CDLL(name)
            except OSError:
                tried.append(name)
        return None

    path = os.environ.get("WARPSOFT_LIBCUBLAS")
    if path:
        try:
            return ctypes.CDLL(path)
        except OSError as e:
            raise ModelError(f"WARPSOFT_LIBCUBLAS={path} does not load: {e}") from e
    lib = by_name()
    if lib is not None:
        return lib
    spec = importlib.util.find_spec("nvidia")
    for root in (spec.submodule_search_locations or []) if spec else []:
        for found in sorted(glob.glob(os.path.join(root, "*", "lib", "libcublas.so*"))
                            + glob.glob(os.path.join(root, "*", "bin", "cublas64_*.dll"))):
            try:
                return ctypes.CDLL(found)
            except OSError:
                tried.append(found)
    for module in ("cupy_backends.cuda.libs.cublas", "torch"):  # either loads libcublas as it imports
        try:
            importlib.import_module(module)
        except ImportError:
            continue
        lib = by_name()
        if lib is not None:
            return lib
    raise ModelError(f"libcublas does not load (tried {', '.join(tried)}): install the CUDA toolkit's cuBLAS "
                     "(or pip install nvidia-cublas-cu12 / nvidia-cublas), or set WARPSOFT_LIBCUBLAS to its path; "
                     "or use blas backend 'cupy' or 'torch', or preconditioner_product='gemm' (Warp's own tile "
                     "product)")


def _installed_cuda_backend():
    """"cublas" where libcublas loads, else "cupy" or "torch", the first that imports; ModelError
    when none does."""
    try:
        load_libcublas()
        return "cublas"
    except ModelError as e:
        reason = str(e)
    for name in ("cupy", "torch"):
        try:
            __import__(name)
            return name
        except ImportError:
            continue
    raise ModelError(f"the blas product on a CUDA device needs cuBLAS, and neither it nor CuPy nor PyTorch "
                     f"loads here: {reason}")


class BlasRestInverse(RotatedRestInverse):
    """The rotated rest inverse whose batch product Y = X A_0^{-1} (the gemm product's row
    layout and conversions) is a library GEMM, `RowsTimesMatrix`: cuBLAS on CUDA (by ctypes, or
    through CuPy or PyTorch), numpy's BLAS on the CPU.

    Args:
        backend: one of BLAS_BACKENDS ("auto": numpy on the CPU; on CUDA cublas where libcublas
            loads, else CuPy if it imports, else PyTorch).
        storage: as RotatedRestInverse's.

    Experimental: not yet measured on a GPU.
    """

    products = ("blas",)

    def __init__(self, *, backend="auto", storage="float32"):
        super().__init__(storage=storage, product="blas")
        if backend not in BLAS_BACKENDS:
            raise ModelError(f"blas backend must be one of {BLAS_BACKENDS}; got {backend!r}")
        self.blas_backend = backend

    def options(self):
        return dict(backend=self.blas_backend, storage=self.storage)

    @property
    def row_layout(self):
        return True

    def _rows_ready(self, pscalar):
        x, y = (self.gemm_rows, self.t2_rows) if self.gemm_cast is None else self.gemm_cast[:2]
        self.blas = RowsTimesMatrix(x, self.P, y, backend=self.blas_backend)

    def _row_product(self, x, y):
        self.blas()
