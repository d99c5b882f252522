"""The numba kernels behind ``plants.fir_kernel.step`` (layout and numerics: see there). Imported
on first use so that commands which never step a large batch do not pay numba's import."""
import os

import numpy as np

from plants.fir_kernel import BLOCK

if "NUMBA_THREADING_LAYER" not in os.environ:
    import numba

    # the OpenMP layer aborts in processes forked after it ran (the runner's worker pool forks)
    numba.config.THREADING_LAYER = "workqueue"

from numba import get_num_threads, njit, prange, set_num_threads  # noqa: E402,F401

_FASTMATH = {"contract"}  # allow fused multiply-add; no reassociation (the sum order is fixed)


@njit(parallel=True, fastmath=_FASTMATH, boundscheck=False, cache=True)
def step_shared(buf, p, wt, drive, out):  # pragma: no cover - compiled
    nblk, _, blk = buf.shape
    k_rows = wt.shape[1]
    batch = drive.shape[0]
    for c in prange(nblk):
        b0 = c * blk
        n = min(blk, batch - b0)
        for j in range(n):
            for i in range(5):
                buf[c, p + i, j] = drive[b0 + j, i]
        a = np.zeros((4, BLOCK), buf.dtype)
        for k in range(k_rows):
            w0 = wt[0, k]
            w1 = wt[1, k]
            w2 = wt[2, k]
            w3 = wt[3, k]
            for j in range(BLOCK):
                x = buf[c, p + k, j]
                a[0, j] += w0 * x
                a[1, j] += w1 * x
                a[2, j] += w2 * x
                a[3, j] += w3 * x
        for j in range(n):
            for o in range(4):
                out[b0 + j, o] = a[o, j]


@njit(parallel=True, fastmath=_FASTMATH, boundscheck=False, cache=True)
def step_per_row(buf, p, wt, drive, out):  # pragma: no cover - compiled
    nblk, _, blk = buf.shape
    k_rows = wt.shape[1]
    batch = drive.shape[0]
    for c in prange(nblk):
        b0 = c * blk
        n = min(blk, batch - b0)
        for j in range(n):
            for i in range(5):
                buf[c, p + i, j] = drive[b0 + j, i]
        a = np.zeros((4, BLOCK), buf.dtype)
        for k in range(k_rows):
            for j in range(BLOCK):
                x = buf[c, p + k, j]
                a[0, j] += wt[c, k, 0, j] * x
                a[1, j] += wt[c, k, 1, j] * x
                a[2, j] += wt[c, k, 2, j] * x
                a[3, j] += wt[c, k, 3, j] * x
        for j in range(n):
            for o in range(4):
                out[b0 + j, o] = a[o, j]
