"""The FIR plant (plant name ``fir``): y_j(n) = sum_i sum_k w_ij[k] x_i(n-k), the paper's model.

Weights have shape (4 outputs, 5 inputs, N taps) for one plant shared by the batch, or
(B, 4, 5, N) for B different plants stepped together (a perturbed family). Input and output units
are volts as recorded on the rig. A plant file (``avcbench identify --out``) is an ``.npz`` holding
``weights`` (4, 5, N), ``fs_hz``, ``method`` and ``note`` (the command that made it).

Stepping keeps a time-major history of the drives, newest first, in a buffer of 2N rows: each new
sample is written at ``pos`` and ``pos + N`` so the last N samples are always one contiguous window,
and one matrix product (B, 5N) @ (5N, 4) gives the outputs (no roll, no copy).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from plants.base import INPUT_NAMES, N_INPUTS, N_OUTPUTS, OUTPUT_NAMES, Plant
from plants.errors import BadInput

DATA_DIR = Path(__file__).resolve().parent / "data"
SHIPPED_PLANT = DATA_DIR / "fir_plant.npz"


class FIRPlant(Plant):
    """Batched MIMO FIR plant. ``weights``: (4, 5, N) shared, or (B, 4, 5, N) one per batch row."""

    def __init__(self, weights: np.ndarray, batch_size: int | None = None, dtype=np.float64,
                 name: str = "fir", fs_hz: float = 1000.0):
        w = np.asarray(weights, dtype=np.float64)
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
        # (.., 4, 5, N) -> (.., N*5, 4) with row index k*5 + i matching the history layout
        wf = np.moveaxis(w, (-1, -3), (-3, -1)).reshape(*w.shape[:-3], n * N_INPUTS, N_OUTPUTS)
        self._wflat = np.ascontiguousarray(wf, dtype=self.dtype)
        self._hist = np.zeros((b, 2 * n * N_INPUTS), dtype=self.dtype)
        self._pos = 0

    # -- stepping ----------------------------------------------------------------------------
    def reset(self, mask=None) -> None:
        if mask is None:
            self._hist[:] = 0
        else:
            self._hist[np.asarray(mask)] = 0

    def window(self) -> np.ndarray:
        """(B, N*5) view of the drive history, newest first: [x0..x4 at lag 0, x0..x4 at lag 1, ...]."""
        p = self._pos * N_INPUTS
        return self._hist[:, p:p + self.taps * N_INPUTS]

    def step(self, drive_v: np.ndarray) -> np.ndarray:
        n5 = self.taps * N_INPUTS
        self._pos = (self._pos - 1) % self.taps
        p = self._pos * N_INPUTS
        drive = np.asarray(drive_v, dtype=self.dtype).reshape(self.batch_size, N_INPUTS)
        self._hist[:, p:p + N_INPUTS] = drive
        self._hist[:, p + n5:p + n5 + N_INPUTS] = drive
        win = self._hist[:, p:p + n5]
        if self.shared:
            return win @ self._wflat
        return np.einsum("bk,bko->bo", win, self._wflat)

    def simulate(self, drive_v: np.ndarray) -> np.ndarray:
        """Open-loop run from the current state by FFT convolution (exact, fast). (B, T, 5) -> (B, T, 4)."""
        from scipy.signal import fftconvolve

        drive = np.asarray(drive_v, dtype=np.float64)
        b, t, _ = drive.shape
        n = self.taps
        past = self.window().reshape(self.batch_size, n, N_INPUTS)[:, ::-1]  # oldest first
        full = np.concatenate([np.broadcast_to(past, (b, n, N_INPUTS)), drive], axis=1)  # (B, N+T, 5)
        w = self.weights if not self.shared else self.weights[None]
        # y[b, n, o] = sum_i (full[b, :, i] * w[b, o, i, :])
        y = fftconvolve(full[:, None, :, :], np.moveaxis(w, -1, -2)[:, :, :, :], axes=2)
        y = y[:, :, n:n + t, :].sum(axis=-1)  # (B, 4, T)
        out = np.moveaxis(y, 1, 2).astype(self.dtype)
        # advance the state as if stepped
        hist = full[:, -n:][:, ::-1].reshape(b, n * N_INPUTS)
        self._pos = 0
        self._hist[:, :n * N_INPUTS] = hist
        self._hist[:, n * N_INPUTS:] = hist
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
