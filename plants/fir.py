"""The FIR plant (plant name ``fir``): y_j(n) = sum_i sum_k w_ij[k] x_i(n-k), the paper's model.

Weights have shape (4 outputs, 5 inputs, N taps) for one plant shared by the batch, or
(B, 4, 5, N) for B different plants stepped together (a perturbed family). Input and output units
are volts as recorded on the rig. A plant file (``avcbench identify --out``) is an ``.npz`` holding
``weights`` (4, 5, N), ``fs_hz``, ``method`` and ``note`` (the command that made it).

Stepping keeps a time-major history of the drives, newest first: ``RING_TAPS * N`` samples x 5 inputs
rows, the window of the last N samples always one contiguous block of 5N rows. Each step writes one
new sample just above the current window and moves the window up by one sample; when the window
reaches the top of the buffer the newest N-1 samples are copied to the bottom (once every R-N+1 steps).
A single plant (B = 1) keeps a 1-D history and uses one numpy matrix-vector product; a batch keeps
one of the histories of ``plants.fir_kernel``: in float32 the C kernel on column blocks from 2 rows
(AVX2/FMA, compiled on first use; numba where no compiler or AVX2 is found); in float64 one BLAS
product per step below 2048 rows and the numba kernel from there (``fir_kernel.compiled_from_batch``;
``avcbench perf`` measures the variants in the same run). Numerics are those of the direct convolution sum, in the same
order for every batch layout and thread count (the tests compare stepping with ``np.convolve`` per
path to 1e-12, and batched with single-plant stepping).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from plants.base import INPUT_NAMES, N_INPUTS, N_OUTPUTS, OUTPUT_NAMES, Plant
from plants.errors import BadInput

DATA_DIR = Path(__file__).resolve().parent / "data"
SHIPPED_PLANT = DATA_DIR / "fir_plant.npz"
RING_TAPS = 6  # history buffer length in filter lengths (one block copy every 5N+1 steps)
_SIMULATE_ROWS_ELEMENTS = 1 << 20  # simulate(): batch rows per FFT block x FFT length


class FIRPlant(Plant):
    """Batched MIMO FIR plant. ``weights``: (4, 5, N) shared, or (B, 4, 5, N) one per batch row.
    ``kernel`` (B > 1): "auto" (by batch size), "blas" or "compiled" (see ``plants.fir_kernel``)."""

    def __init__(self, weights: np.ndarray, batch_size: int | None = None, dtype=np.float64,
                 name: str = "fir", fs_hz: float = 1000.0, kernel: str = "auto"):
        w = np.array(weights, dtype=np.float64)   # a copy: set_rows writes into it
        if w.ndim == 3:
            shared = True
            b = 1 if batch_size is None else batch_size
        elif w.ndim == 4:
            shared = False
            if batch_size is not None and batch_size != w.shape[0]:
                raise ValueError(f"batch_size {batch_size} does not match weights for {w.shape[0]} plants")
            b = w.shape[0]
        else:
            raise ValueError(f"FIR weights must be (4, 5, N) or (B, 4, 5, N), got shape {w.shape}")
        if w.shape[-3:-1] != (N_OUTPUTS, N_INPUTS):
            raise ValueError(f"FIR weights must have 4 outputs x 5 inputs, got shape {w.shape}")
        super().__init__(b, dtype)
        self.name = name
        self.fs_hz = float(fs_hz)
        self.shared = shared
        self.weights = w  # float64 master copy
        self.taps = n = w.shape[-1]
        self._k = k = n * N_INPUTS  # rows of one window: index lag*5 + input
        # (.., 4, 5, N) -> (.., 4, N*5) with column index lag*5 + i matching the history layout
        wt = np.swapaxes(w, -1, -2).reshape(*w.shape[:-2], k)  # (.., 4, 5N)
        self._rows = RING_TAPS * n * N_INPUTS
        self._p = self._rows - k  # row of the newest sample; the window is rows _p .. _p + 5N
        if b == 1:
            # one plant: a 1-D history and one matrix-vector product (fewer numpy calls per step)
            self._col = np.zeros(self._rows, dtype=self.dtype)
            self._wt1 = np.ascontiguousarray(wt if shared else wt[0], dtype=self.dtype)
            self._hist = None
        else:
            from plants.fir_kernel import make_history

            self._col = None
            self._hist = make_history(b, self._rows, wt, shared, self.dtype, kernel)

    # -- stepping ----------------------------------------------------------------------------
    def reset(self, mask=None) -> None:
        if mask is None:
            self._hist.clear() if self._hist is not None else self._col.fill(0)
            return
        mask = np.asarray(mask).reshape(-1)
        rows = np.flatnonzero(mask) if mask.dtype == bool else mask
        if self._hist is not None:
            self._hist.clear(rows)
        elif rows.size:
            self._col[:] = 0

    def window(self) -> np.ndarray:
        """(B, N*5) drive history, newest first: [x0..x4 at lag 0, x0..x4 at lag 1, ...]."""
        if self._hist is None:
            return self._col[self._p:self._p + self._k][None]
        return self._hist.window(self._p)

    def set_rows(self, rows, window=None, weights=None) -> None:
        """Overwrite batch rows ``rows`` (R,): their drive history with ``window`` (R, N*5), newest
        first as ``window()``, and/or (per-row plants) their taps with ``weights`` (R, 4, 5, N)."""
        rows = np.asarray(rows, dtype=np.int64).reshape(-1)
        if window is not None:
            win = np.asarray(window, dtype=self.dtype).reshape(rows.size, self._k)
            if self._hist is not None:
                self._hist.set_window(self._p, rows, win)
            elif rows.size:
                self._col[self._p:self._p + self._k] = win[-1]
        if weights is not None:
            if self.shared:
                raise ValueError("set_rows(weights=...) needs a plant with per-row weights")
            w = np.asarray(weights, dtype=np.float64).reshape(rows.size, N_OUTPUTS, N_INPUTS, self.taps)
            self.weights[rows] = w
            wt = np.swapaxes(w, -1, -2).reshape(rows.size, N_OUTPUTS, self._k)
            if self._hist is not None:
                self._hist.set_weights(rows, wt)
            elif rows.size:
                self._wt1[:] = wt[-1]

    def _wrap(self) -> int:
        """Copy the newest N-1 samples to the bottom of the buffer; return the new write row."""
        keep = self._k - N_INPUTS
        if self._hist is None:
            self._col[self._rows - keep:] = self._col[:keep]
        else:
            self._hist.copy_rows(self._rows - keep, 0, keep)
        return self._rows - keep - N_INPUTS

    def step(self, drive_v: np.ndarray) -> np.ndarray:
        """Apply drives x0..x4 (B, 5) V for one sample; return sensors d1..d4 (B, 4) V (a new array;
        its memory may be column-major)."""
        d = np.asarray(drive_v)
        p = self._p - N_INPUTS
        if p < 0:
            p = self._wrap()
        self._p = p
        if self._hist is None:
            col = self._col
            col[p:p + N_INPUTS] = d.reshape(N_INPUTS)  # raises on a wrong size
            return np.dot(self._wt1, col[p:p + self._k])[None]
        if d.shape != (self.batch_size, N_INPUTS):
            d = d.reshape(self.batch_size, N_INPUTS)
        return self._hist.step(p, d)

    def simulate(self, drive_v: np.ndarray) -> np.ndarray:
        """Open-loop run from the current state by FFT convolution (exact to rounding, fast).
        Drives (B, T, 5) V -> sensors (B, T, 4) V; the state advances as if stepped T times."""
        drive = np.asarray(drive_v, dtype=np.float64)
        b, t, _ = drive.shape
        if b != self.batch_size:
            raise ValueError(f"simulate: drive batch {b} != plant batch {self.batch_size}")
        n, k = self.taps, self._k
        past = self.window().reshape(b, n, N_INPUTS)[:, ::-1]  # oldest first
        full = np.concatenate([past.astype(np.float64), drive], axis=1)  # (B, N+T, 5)
        nfft = 1 << int(np.ceil(np.log2(n + t + n)))
        out = np.empty((b, t, N_OUTPUTS), dtype=self.dtype)
        wf = np.fft.rfft(self.weights, n=nfft, axis=-1) if self.shared else None   # (4, 5, F)
        rows = max(1, _SIMULATE_ROWS_ELEMENTS // nfft)  # row blocks bound the spectra's memory
        for r in range(0, b, rows):
            xf = np.fft.rfft(full[r:r + rows], n=nfft, axis=1)                      # (b', F, 5)
            if self.shared:
                yf = np.einsum("bfi,oif->bfo", xf, wf)
            else:
                yf = np.einsum("bfi,boif->bfo", xf, np.fft.rfft(self.weights[r:r + rows], n=nfft, axis=-1))
            out[r:r + rows] = np.fft.irfft(yf, n=nfft, axis=1)[:, n:n + t]
        # advance the state as if stepped: the newest N samples, newest first, at the top
        self._p = self._rows - k
        self.set_rows(np.arange(b), window=full[:, -n:][:, ::-1].reshape(b, k))
        return out

    # -- analysis ----------------------------------------------------------------------------
    def impulse_response(self) -> np.ndarray:
        """The taps: (4, 5, N) or (B, 4, 5, N), volts out per volt in."""
        return self.weights.copy()

    def frequency_response(self, freqs_hz) -> np.ndarray:
        """Complex response at ``freqs_hz`` (F,): (4, 5, F) or (B, 4, 5, F)."""
        f = np.atleast_1d(np.asarray(freqs_hz, dtype=np.float64))
        k = np.arange(self.taps)
        e = np.exp(-2j * np.pi * np.outer(k, f) / self.fs_hz)  # (N, F)
        return self.weights @ e


def save_plant_file(path, weights: np.ndarray, fs_hz: float, method: str, note: str, nmse=None) -> None:
    """Write a plant file atomically (see the module docstring)."""
    from plants.fileio import atomic_save_npz

    w = np.asarray(weights, dtype=np.float64)
    if w.ndim != 3 or w.shape[:2] != (N_OUTPUTS, N_INPUTS):
        raise ValueError(f"plant weights must be (4, 5, N), got {w.shape}")
    extra = {} if nmse is None else {"nmse": np.asarray(nmse, dtype=np.float64)}
    atomic_save_npz(path, weights=w, fs_hz=np.float64(fs_hz), method=np.str_(method), note=np.str_(note),
                    input_names=np.array(INPUT_NAMES), output_names=np.array(OUTPUT_NAMES), **extra)


def load_plant_file(path) -> dict:
    """Read and check a plant file. A missing, truncated or mis-shaped file raises ``BadInput``."""
    path = Path(path)
    if not path.is_file():
        raise BadInput(f"{path}: no such plant file")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except Exception as exc:
        raise BadInput(f"{path}: not a readable plant file ({type(exc).__name__})") from None
    if "weights" not in data:
        raise BadInput(f"{path}: plant file has no 'weights' array")
    w = data["weights"]
    if w.ndim != 3 or w.shape[:2] != (N_OUTPUTS, N_INPUTS) or w.shape[2] < 1:
        raise BadInput(f"{path}: 'weights' must have shape (4, 5, N), got {tuple(w.shape)}")
    if not np.all(np.isfinite(w)):
        raise BadInput(f"{path}: 'weights' holds NaN or inf")
    data["fs_hz"] = float(data.get("fs_hz", 1000.0))
    return data


def load_fir_plant(path=None, batch_size: int = 1, dtype=np.float64, name: str | None = None) -> FIRPlant:
    """The shipped identified plant (``fir``), or the plant file at ``path`` (``fir:PATH``)."""
    p = SHIPPED_PLANT if path is None else Path(path)
    if path is None and not p.is_file():
        raise BadInput(f"the shipped FIR plant {p} is missing: regenerate it with `avcbench identify --out {p}`")
    data = load_plant_file(p)
    return FIRPlant(data["weights"], batch_size=batch_size, dtype=dtype,
                    name=name or ("fir" if path is None else f"fir:{path}"), fs_hz=data["fs_hz"])
