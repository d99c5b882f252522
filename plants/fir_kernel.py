"""Histories for stepping many FIR plants at once (``plants.fir.FIRPlant`` with B > 1).

Both keep the drive history time-major, newest first: history row ``lag * 5 + i`` holds drive x_i at
that lag and the window of the newest N samples is rows ``p .. p + 5N`` (``FIRPlant`` moves ``p``
and wraps the buffer). They differ in where the batch goes:

- ``GemmHistory`` (B < ``compiled_from_batch()``): a (rows, B) array; the outputs are one BLAS product
  (4, 5N) @ (5N, B) over the contiguous window, split into column chunks small enough that OpenBLAS
  runs each on one thread (its threaded path for these skinny products was 10-30x slower on a shared
  2-core machine). Per-row weights: one per-column contraction (einsum).
- ``BlockedHistory`` (from ``compiled_from_batch()`` rows): column blocks, (nblk, rows, BLOCK), batch
  row b in block ``b // BLOCK``, column ``b % BLOCK``, so each block's window is one contiguous
  (5N, BLOCK) slab. A compiled kernel keeps a block's 4 x BLOCK outputs in vector registers while the
  slab streams through once (4 fused multiply-adds per loaded value) and writes the new sample in the
  same call. float32 uses the C kernel ``plants/csrc/fir_step.c`` (AVX2/FMA intrinsics, built on first
  use by ``plants._fir_c``; its own thread pool, which it uses only while that is faster than the
  caller alone, measured online); float64, or a machine without a C compiler or AVX2, or
  ``AVCBENCH_FIR_KERNEL=numba``, uses numba (``plants._fir_numba``). A skinny GEMM wastes most of its
  micro-kernel on this shape; these kernels do not (``avcbench perf`` reports them and BLAS, measured in
  the same run). Both add the same terms in the same order (lag-major, then input; one fused
  multiply-add per term, from 0) for every row, block and thread, so their results are bit-identical
  to each other, for any thread count and row position; BLAS differs from them by float rounding only.
"""
from __future__ import annotations

import os
import weakref

import numpy as np

from plants.errors import BadInput

BLOCK = 16                 # batch columns per block: 4 outputs x 16 float32 = 8 AVX2 registers
COMPILED_FROM_BATCH = 2048  # numba: below this BLAS is as fast (numba's workqueue wakes its threads per call, ~50 us here)
C_FROM_BATCH = 2            # the C kernel (float32): faster than BLAS from 2 rows (``avcbench perf``, same run)
C_POOL_FROM_BLOCKS = 16     # the C kernel tries its thread pool from this many blocks (256 rows)
C_PREFETCH_ROWS = 16        # software prefetch distance of the C kernel, history rows (1 KB)
_OPENBLAS_SINGLE_THREAD_MNK = 4 * 65536  # OpenBLAS gemm runs one thread at or below this m*n*k


KERNELS = ("auto", "blas", "compiled", "numba")
ENV_THREADS = "AVCBENCH_FIR_THREADS"  # threads of the C kernel (default: the CPUs this process may use)


def c_kernel(dtype):
    """The C kernel (``plants._fir_c.load()``) if it serves ``dtype`` here, else None."""
    if np.dtype(dtype) != np.float32:
        return None
    from plants import _fir_c

    return _fir_c.load()


def compiled_from_batch(dtype=np.float32) -> int:
    """The batch size from which "auto" steps with ``BlockedHistory``: ``C_FROM_BATCH`` where the C
    kernel serves ``dtype``, else ``COMPILED_FROM_BATCH`` (numba)."""
    return C_FROM_BATCH if c_kernel(dtype) is not None else COMPILED_FROM_BATCH


def make_history(batch: int, rows: int, wt: np.ndarray, shared: bool, dtype, kernel: str = "auto"):
    """The history for ``batch`` plants: ``wt`` (4, 5N) shared or (B, 4, 5N) per row (history-row order).
    ``kernel``: "blas" (``GemmHistory``), "compiled" (``BlockedHistory``: C for float32 where available,
    else numba), "numba" (``BlockedHistory`` on numba) or "auto" (by batch size, ``compiled_from_batch``)."""
    if kernel not in KERNELS:
        raise ValueError(f"kernel must be one of {', '.join(KERNELS)}, got {kernel!r}")
    if kernel == "auto":
        kernel = "compiled" if batch >= compiled_from_batch(dtype) else "blas"
    if kernel == "blas":
        return GemmHistory(batch, rows, wt, shared, dtype)
    return BlockedHistory(batch, rows, wt, shared, dtype, use_c=kernel == "compiled")


def compiled_threads() -> int:
    """Threads of the numba kernel: numba's configured count (``NUMBA_NUM_THREADS``, the CPU count
    by default)."""
    import numba

    return int(numba.config.NUMBA_NUM_THREADS)


def c_threads() -> int:
    """Threads the C kernel may use: ``$AVCBENCH_FIR_THREADS``, else the CPUs this process may run on."""
    env = os.environ.get(ENV_THREADS, "").strip()
    if env:
        try:
            n = int(env)
        except ValueError:
            raise BadInput(f"{ENV_THREADS}={env!r}: not a whole number of threads") from None
        if n < 1:
            raise BadInput(f"{ENV_THREADS}={env!r}: needs at least 1 thread")
        return min(n, 64)
    try:
        return max(1, min(len(os.sched_getaffinity(0)), 64))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, min(os.cpu_count() or 1, 64))


class GemmHistory:
    """(rows, B) time-major history; outputs by BLAS (see the module docstring)."""

    kernel = "blas"

    def __init__(self, batch, rows, wt, shared, dtype):
        self.batch, self.shared = batch, shared
        self.k = wt.shape[-1]
        self.buf = np.zeros((rows, batch), dtype=dtype)
        self.wt = (np.ascontiguousarray(wt, dtype=dtype) if shared
                   else np.ascontiguousarray(np.moveaxis(wt, 0, -1).swapaxes(0, 1), dtype=dtype))  # (5N, 4, B)
        cols = max(8, _OPENBLAS_SINGLE_THREAD_MNK // (4 * self.k))
        self.chunks = [slice(c, min(c + cols, batch)) for c in range(0, batch, cols)]

    def step(self, p: int, drive: np.ndarray) -> np.ndarray:
        buf = self.buf
        buf[p:p + 5] = drive.T
        win = buf[p:p + self.k]
        if not self.shared:
            return np.einsum("kb,kob->ob", win, self.wt).T
        if len(self.chunks) == 1:
            return (self.wt @ win).T
        out = np.empty((4, self.batch), dtype=buf.dtype)
        for sl in self.chunks:
            np.matmul(self.wt, win[:, sl], out=out[:, sl])
        return out.T

    def clear(self, rows=None) -> None:
        if rows is None:
            self.buf[:] = 0
        else:
            self.buf[:, rows] = 0

    def window(self, p: int) -> np.ndarray:
        return self.buf[p:p + self.k].T

    def set_window(self, p: int, rows, win: np.ndarray) -> None:
        self.buf[p:p + self.k, rows] = win.T

    def set_weights(self, rows, wt_rows: np.ndarray) -> None:
        self.wt[:, :, rows] = np.moveaxis(wt_rows, 0, -1).swapaxes(0, 1)

    def copy_rows(self, dst: int, src: int, n: int) -> None:
        self.buf[dst:dst + n] = self.buf[src:src + n]


class BlockedHistory:
    """(nblk, rows, BLOCK) column-blocked history; outputs by the C kernel (float32, where available
    and ``use_c``) or numba. ``kernel`` says which: "c" or "numba"."""

    def __init__(self, batch, rows, wt, shared, dtype, use_c: bool = True):
        self.batch, self.shared = batch, shared
        self.k = wt.shape[-1]
        self.nblk = (batch + BLOCK - 1) // BLOCK
        self.buf = np.zeros((self.nblk, rows, BLOCK), dtype=dtype)  # padding columns stay zero
        if shared:
            self.wt = np.ascontiguousarray(wt, dtype=dtype)                          # (4, 5N)
        else:
            full = np.zeros((self.nblk * BLOCK, 4, self.k), dtype=dtype)
            full[:batch] = wt
            self.wt = np.ascontiguousarray(full.reshape(self.nblk, BLOCK, 4, self.k).transpose(0, 3, 2, 1))
        self._c = c_kernel(dtype) if use_c else None
        if self._c is not None:
            self.kernel = "c"
            self.threads = c_threads() if self.nblk >= C_POOL_FROM_BLOCKS else 1
            self.chunk_blocks = max(2, self.nblk // 16)  # ~16 claims per step: dynamic balance, little contention
            self._nchunk = -(-self.nblk // self.chunk_blocks)
            self._wt_c = np.ascontiguousarray(self.wt.T) if shared else self.wt        # shared: (5N, 4)
            self.adaptive = True  # let the kernel choose pool or caller alone (False: ``threads`` as set)
            self._tune = np.zeros(8, dtype=np.int64)  # that choice's state (see fir_step.c)
            self._calls = 0
            self.worker_chunks = 0  # chunks the pool's workers ran so far (the rest ran on the caller)
            # addresses read once (``.ctypes.data`` costs ~3 us here): these arrays are only ever
            # written in place, never replaced
            self._ptr = (self.buf.ctypes.data, self._wt_c.ctypes.data, self._tune.ctypes.data)
            self._rows, self._per_row, self._out_shape = self.buf.shape[1], 0 if shared else 1, (batch, 4)
            # a pre-empted pool worker may still read this history after a step returned (its result
            # is dropped): its arrays are released only once no worker reads a published job
            weakref.finalize(self, self._c.quiesce)
        else:
            self.kernel = "numba"
            self.threads = compiled_threads()
            from plants import _fir_numba  # numba is imported only for a large batch (~0.4 s)

            self._nb = _fir_numba

    def step(self, p: int, drive: np.ndarray) -> np.ndarray:
        if self._c is not None:
            out = np.empty(self._out_shape, np.float32)
            self._calls = calls = self._calls + 1  # odd calls walk the blocks backwards: cached slabs first
            buf_ptr, wt_ptr, tune_ptr = self._ptr
            args = (buf_ptr, self.nblk, self._rows, p, wt_ptr, self.k, self._per_row)
            opts = (self.threads, self.chunk_blocks, C_PREFETCH_ROWS, calls & 1, tune_ptr if self.adaptive else 0)
            try:  # the kernel checks the drive: C-contiguous float32 (B, 5)
                mine = self._c.step(*args, drive, self.batch, out, *opts)
            except ValueError:
                mine = self._c.step(*args, np.ascontiguousarray(drive, dtype=np.float32), self.batch, out, *opts)
            self.worker_chunks += self._nchunk - mine
            return out
        out = np.empty((self.batch, 4), dtype=self.buf.dtype)
        nb = self._nb
        if nb.get_num_threads() != self.threads:
            nb.set_num_threads(self.threads)
        (nb.step_shared if self.shared else nb.step_per_row)(self.buf, p, self.wt, drive, out)
        return out

    @property
    def pool_share(self) -> float:
        """Share of the steps so far that the C kernel's online choice ran on its thread pool (0 for numba)."""
        if self._c is None or not self._tune[0]:
            return 0.0
        return float(self._tune[5]) / float(self._tune[0])

    @staticmethod
    def _idx(rows):
        r = np.arange(0) if rows is None else np.asarray(rows, dtype=np.int64).reshape(-1)
        return r // BLOCK, r % BLOCK

    def clear(self, rows=None) -> None:
        if rows is None:
            self.buf[:] = 0
        else:
            blk, col = self._idx(rows)
            self.buf[blk, :, col] = 0

    def window(self, p: int) -> np.ndarray:
        w = self.buf[:, p:p + self.k, :].transpose(0, 2, 1)                   # (nblk, BLOCK, 5N)
        return np.ascontiguousarray(w).reshape(-1, self.k)[:self.batch]

    def set_window(self, p: int, rows, win: np.ndarray) -> None:
        blk, col = self._idx(np.arange(self.batch) if isinstance(rows, slice) else rows)
        self.buf[blk, p:p + self.k, col] = win

    def set_weights(self, rows, wt_rows: np.ndarray) -> None:
        blk, col = self._idx(rows)
        self.wt[blk, :, :, col] = np.swapaxes(wt_rows, -1, -2)               # (R, 5N, 4)

    def copy_rows(self, dst: int, src: int, n: int) -> None:
        self.buf[:, dst:dst + n] = self.buf[:, src:src + n]
