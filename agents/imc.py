"""The internal-model observation of an RL actor: the history of the estimated disturbance.

An actor with ``observe = "disturbance"`` does not see the raw sensors. It sees
d^(n) = y(n) - sum_m s^[m] u(n-m), the sensors less what the design model's secondary paths s^
(the model's actuator -> sensor taps, (4, 4, M)) say its own drives put there. The layout is the
paper's (``agents.mlp``: 50 samples x 4 channels, newest first, volts). This is internal model
control, the form ``fxlms-fb`` uses. On its own model the loop is then open: the actor is a
feed-forward filter of the disturbance, and every bounded actor is stable there. On another plant (the
rig, a perturbed member) the mismatch closes a loop again, and its margin is what decides.

The observer keeps, per row, the last M applied drives and the last 50 estimates; both start at zero
(the drives before a reset were zero). Only the design model is used, never the plant the actor
runs on.
"""
from __future__ import annotations

import numpy as np

from agents.base import N_ACTUATORS, N_SENSORS

HISTORY = 50
OBSERVE = ("sensors", "disturbance")
"""What an actor observes: the sensors (the paper's state) or the disturbance estimate."""


class DisturbanceObserver:
    """Batched d^ history from the sensors and the drives applied, with the design model's taps.

    ``weights``: the design model's FIR taps (4, 5, M) (column 0 the exciter, ignored here).
    ``push(y, u)``: y(n) (B, 4) V, the sensors answering drive u(n) (B, 4) V; returns the
    observation (B, 200) float32 with d^(n) newest."""

    def __init__(self, weights: np.ndarray, batch_size: int):
        w = np.asarray(weights, dtype=np.float64)
        if w.ndim != 3 or w.shape[0] != N_SENSORS or w.shape[1] != N_ACTUATORS + 1:
            raise ValueError(f"design model taps must be (4, 5, M), got {w.shape}")
        self.s = np.ascontiguousarray(w[:, 1:, :].transpose(2, 0, 1))   # (M, sensor, actuator)
        self.reset(batch_size)

    def reset(self, batch_size: int) -> None:
        self.u = np.zeros((batch_size, self.s.shape[0], N_ACTUATORS))   # u(n), u(n-1), ..., newest first
        self.d = np.zeros((batch_size, HISTORY, N_SENSORS))

    def reset_rows(self, rows: np.ndarray, sensor_history: np.ndarray | None = None) -> None:
        """Rows that start again with no drives applied: their estimate history is the sensors'
        own (``sensor_history`` (R, 200) in the observation layout), or zeros."""
        self.u[rows] = 0.0
        self.d[rows] = 0.0 if sensor_history is None else np.asarray(sensor_history).reshape(-1, HISTORY, N_SENSORS)

    def push(self, sensors_v: np.ndarray, drives_v: np.ndarray) -> np.ndarray:
        self.u[:, 1:] = self.u[:, :-1]
        self.u[:, 0] = drives_v
        model_part = np.einsum("mja,bma->bj", self.s, self.u)
        self.d[:, 1:] = self.d[:, :-1]
        self.d[:, 0] = np.asarray(sensors_v, dtype=np.float64) - model_part
        return self.observation()

    def observation(self) -> np.ndarray:
        return self.d.reshape(self.d.shape[0], HISTORY * N_SENSORS).astype(np.float32)
