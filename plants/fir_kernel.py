"""Histories for stepping many FIR plants at once (``plants.fir.FIRPlant`` with B > 1).

Both keep the drive history time-major, newest first: history row ``lag * 5 + i`` holds drive x_i at
that lag and the window of the newest N samples is rows ``p .. p + 5N`` (``FIRPlant`` moves ``p``
and wraps the buffer). They differ in where the batch goes:

- ``GemmHistory`` (B < ``COMPILED_FROM_BATCH``): a (rows, B) array; the outputs are one BLAS product
  (4, 5N) @ (5N, B) over the contiguous window, split into column chunks small enough that OpenBLAS
  runs each on one thread (its threaded path for these skinny products was 10-30x slower on a shared
  2-core machine). Per-row weights: one per-column contraction (einsum).
- ``BlockedHistory`` (B >= ``COMPILED_FROM_BATCH``): column blocks, (nblk, rows, BLOCK), batch row b
  in block ``b // BLOCK``, column ``b % BLOCK``, so each block's window is one contiguous
  (5N, BLOCK) slab. The compiled kernel (numba, ``plants._fir_numba``) keeps a block's 4 x BLOCK
  outputs in vector registers while the slab streams through once (4 fused multiply-adds per loaded
  value), writes the new sample in the same call, and splits the blocks across threads. A skinny
  GEMM wastes most of its micro-kernel on this shape; the kernel does not (``avcbench perf`` reports
  both, measured in the same run). It adds the same terms in the same order (lag-major, then input)
  for every row, block and thread, so its results are bit-identical for any thread count and row
  position; the two histories differ by float rounding only.
"""
from __future__ import annotations

import numpy as np

BLOCK = 16                 # batch columns per block: 4 outputs x 16 float32 = 8 AVX2 registers
COMPILED_FROM_BATCH = 2048  # below this BLAS is as fast: numba's workqueue wakes its threads per call (~50 us on this VM)
_OPENBLAS_SINGLE_THREAD_MNK = 4 * 65536  # OpenBLAS gemm runs one thread at or below this m*n*k


KERNELS = ("auto", "blas", "compiled")


def make_history(batch: int, rows: int, wt: np.ndarray, shared: bool, dtype, kernel: str = "auto"):
    """The history for ``batch`` plants: ``wt`` (4, 5N) shared or (B, 4, 5N) per row (history-row order).
    ``kernel``: "blas" (``GemmHistory``), "compiled" (``BlockedHistory``) or "auto" (by batch size)."""
    if kernel not in KERNELS:
        raise ValueError(f"kernel must be one of {', '.join(KERNELS)}, got {kernel!r}")
    compiled = kernel == "compiled" or (kernel == "auto" and batch >= COMPILED_FROM_BATCH)
    return (BlockedHistory if compiled else GemmHistory)(batch, rows, wt, shared, dtype)


def compiled_threads() -> int:
    """Threads of the compiled kernel: numba's configured count (``NUMBA_NUM_THREADS``, the CPU count
    by default)."""
    import numba

    return int(numba.config.NUMBA_NUM_THREADS)


class GemmHistory:
    """(rows, B) time-major history; outputs by BLAS (see the module docstring)."""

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
    """(nblk, rows, BLOCK) column-blocked history; outputs by the compiled kernel."""

    def __init__(self, batch, rows, wt, shared, dtype):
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
        self.threads = compiled_threads()
        from plants import _fir_numba  # numba is imported only for a large batch (~0.4 s)

        self._nb = _fir_numba

    def step(self, p: int, drive: np.ndarray) -> np.ndarray:
        nb = self._nb
        if nb.get_num_threads() != self.threads:
            nb.set_num_threads(self.threads)
        out = np.empty((self.batch, 4), dtype=self.buf.dtype)
        (nb.step_shared if self.shared else nb.step_per_row)(self.buf, p, self.wt, drive, out)
        return out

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
