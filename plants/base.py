"""The plant interface shared by every member of the family (fir, ode, rig, perturbed).

A plant is a batched discrete-time system at ``fs_hz`` with 5 inputs, in volts as driven on the rig,
``x0`` (exciter) and ``x1..x4`` (actuators), and 4 outputs ``d1..d4`` (accelerometers, volts; 1 mV =
0.1 m/s^2). ``step(drive_v)`` applies one sample of drives to B plants at once and returns the sensor
sample that follows it. Inputs and outputs are numpy arrays of the plant's dtype (float64 default);
the TorchRL environment converts at its boundary (zero-copy).
"""
from __future__ import annotations

import numpy as np

INPUT_NAMES = ("x0", "x1", "x2", "x3", "x4")
OUTPUT_NAMES = ("d1", "d2", "d3", "d4")
N_INPUTS = len(INPUT_NAMES)
N_OUTPUTS = len(OUTPUT_NAMES)
FS_HZ = 1000.0


class Plant:
    """Base class of the plant family. Subclasses implement ``reset`` and ``step``.

    Attributes: ``name`` (the --plant name that built it), ``batch_size`` B, ``dtype``, ``fs_hz``.
    """

    name: str = "plant"
    n_inputs: int = N_INPUTS
    n_outputs: int = N_OUTPUTS
    fs_hz: float = FS_HZ
    linear: bool = True  # False for the rig (hardening isolators, quantisation)

    def __init__(self, batch_size: int = 1, dtype=np.float64):
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.batch_size = int(batch_size)
        self.dtype = np.dtype(dtype)

    def reset(self, mask: np.ndarray | None = None) -> None:
        """Return the plants to rest (all rows, or the rows where the bool ``mask`` (B,) is True)."""
        raise NotImplementedError

    def step(self, drive_v: np.ndarray) -> np.ndarray:
        """Apply drives x0..x4 (B, 5) V for one sample; return sensors d1..d4 (B, 4) V."""
        raise NotImplementedError

    def manual_seed(self, seed: int) -> None:
        """Seed the plant's own randomness (sensor noise). Deterministic plants ignore it."""

    def simulate(self, drive_v: np.ndarray) -> np.ndarray:
        """Open-loop run from the current state: drives (B, T, 5) V -> sensors (B, T, 4) V."""
        drive_v = np.asarray(drive_v, dtype=self.dtype)
        out = np.empty((drive_v.shape[0], drive_v.shape[1], self.n_outputs), dtype=self.dtype)
        for n in range(drive_v.shape[1]):
            out[:, n] = self.step(drive_v[:, n])
        return out
