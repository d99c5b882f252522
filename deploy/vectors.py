"""Closed-loop test vectors: run a Python controller against a small plant of our own and record what
it was given and what it answered, so the C kernel can be replayed on exactly the same sequence.

The plant is pure numpy and seeded: a random decaying FIR primary path from a 52 + 55 + 58 Hz exciter
to the 4 sensors, and a random decaying 4x4 FIR secondary path (one sample of delay) from the drives,
plus a little sensor noise. It only has to make the sensor sequence realistic (tonal, correlated
with the drives, about 0.1 V); it is not a model of the rig.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from agents.base import DRIVE_LIMIT_V, N_ACTUATORS, N_SENSORS, Controller

FS_HZ = 1000.0


@dataclass(frozen=True)
class TestPlant:
    """y(n) = sum_k P[:, k] x0(n-k) + sum_k S[:, :, k] u(n-k) + noise; S[:, :, 0] = 0 (one sample delay).

    primary: (4, taps) V/V; secondary: (4 sensors, 4 actuators, taps) V/V; tones_hz/amps_v: exciter."""

    primary: np.ndarray
    secondary: np.ndarray
    tones_hz: tuple[float, ...] = (52.0, 55.0, 58.0)
    amps_v: tuple[float, ...] = (0.5, 0.8, 0.5)
    noise_v: float = 2e-3

    @staticmethod
    def random(seed: int = 0, taps: int = 24) -> "TestPlant":
        rng = np.random.default_rng(seed)
        decay = np.exp(-np.arange(taps) / 6.0)
        primary = 0.08 * rng.standard_normal((N_SENSORS, taps)) * decay
        secondary = 0.05 * rng.standard_normal((N_SENSORS, N_ACTUATORS, taps)) * decay
        secondary[:, :, 0] = 0.0
        return TestPlant(primary, secondary)


def record_closed_loop(controller: Controller, steps: int = 10_000, seed: int = 0,
                       plant: TestPlant | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Run ``controller`` (batch 1, reset first) for ``steps`` samples at 1 kHz on the test plant.

    Returns (inputs (steps, 4 or 5) float32: sensors y(n-1) in V, then x0(n) in V when the controller
    ``uses_reference``; drives (steps, 4) float32 in V: the controller's answer clamped to +-2 V, as the
    loop applies it). Sensor and reference samples are rounded to float32 before the controller sees
    them, so the C kernel, which takes float32, is given exactly the same numbers."""
    plant = plant or TestPlant.random(seed)
    rng = np.random.default_rng(seed + 1)
    taps = plant.primary.shape[1]
    n = np.arange(steps + taps)
    phases = rng.uniform(0, 2 * np.pi, len(plant.tones_hz))
    x0 = sum(a * np.sin(2 * np.pi * f * n / FS_HZ + ph) for f, a, ph in zip(plant.tones_hz, plant.amps_v, phases))
    x0 = x0.astype(np.float32).astype(np.float64)
    noise = plant.noise_v * rng.standard_normal((steps + taps, N_SENSORS))
    uses_ref = bool(getattr(controller, "uses_reference", False))
    u_hist = np.zeros((taps, N_ACTUATORS))  # u_hist[k] = u(n-k)
    y_prev = np.zeros(N_SENSORS, dtype=np.float32)
    inputs = np.zeros((steps, N_SENSORS + (1 if uses_ref else 0)), dtype=np.float32)
    drives = np.zeros((steps, N_ACTUATORS), dtype=np.float32)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # one thread: the same reduction order every run (deterministic vectors)
    try:
        controller.reset(1)
        for k in range(steps):
            t = k + taps  # index into the exciter/noise arrays
            sensors = y_prev.astype(np.float64)[None, :]
            ref = np.array([x0[t]]) if uses_ref else None
            u = np.asarray(controller.step(sensors, ref), dtype=np.float64).reshape(N_ACTUATORS)
            u = np.clip(u, -DRIVE_LIMIT_V, DRIVE_LIMIT_V).astype(np.float32)
            inputs[k, :N_SENSORS] = y_prev
            if uses_ref:
                inputs[k, N_SENSORS] = np.float32(x0[t])
            drives[k] = u
            u_hist = np.roll(u_hist, 1, axis=0)
            u_hist[0] = u
            x_win = x0[t - taps + 1:t + 1][::-1]  # x0(n-k), k = 0..taps-1
            y = plant.primary @ x_win + np.einsum("sak,ka->s", plant.secondary, u_hist) + noise[t]
            y_prev = y.astype(np.float32)
    finally:
        torch.set_num_threads(threads)
    if not (np.all(np.isfinite(inputs)) and np.all(np.isfinite(drives))):
        raise RuntimeError("closed-loop recording produced non-finite values")
    return inputs, drives


def run_on_plant(controller: Controller, plant, x0: np.ndarray, record: bool = False):
    """Run ``controller`` (batch 1, reset first) in the loop with ``plant`` (a ``plants.base.Plant`` of
    batch 1, reset first) for the exciter drive ``x0`` (T,) V, the loop of ``agents.base``:
    u(n) = controller(y(n-1), x0(n)), clipped to +-2 V, y(n) = plant([x0(n), u(n)]).

    record=False: an adaptation run (nothing returned). record=True: sensor and reference samples
    are rounded to float32 before the controller sees them (the C kernel takes float32, so it is
    given exactly the same numbers) and (inputs (T, 4 or 5) float32: y(n-1) [, x0(n)] V, drives
    (T, 4) float32: the clipped answers, V) is returned; the plant is then driven by exactly these
    float32 drives (as the kernel gives them), which a closed-loop replay relies on."""
    x0 = np.asarray(x0, dtype=np.float64).reshape(-1)
    if record:
        x0 = x0.astype(np.float32).astype(np.float64)
    steps = x0.shape[0]
    uses_ref = bool(getattr(controller, "uses_reference", False))
    inputs = np.zeros((steps, N_SENSORS + (1 if uses_ref else 0)), dtype=np.float32) if record else None
    drives = np.zeros((steps, N_ACTUATORS), dtype=np.float32) if record else None
    plant.reset()
    controller.reset(1)
    y_prev = np.zeros((1, N_SENSORS))
    full = np.zeros((1, 1 + N_ACTUATORS))
    for k in range(steps):
        if record:
            y_prev = y_prev.astype(np.float32).astype(np.float64)
        u = np.asarray(controller.step(y_prev, x0[k:k + 1] if uses_ref else None), dtype=np.float64).reshape(1, -1)
        u = np.clip(u, -DRIVE_LIMIT_V, DRIVE_LIMIT_V)
        if record:
            u = u.astype(np.float32).astype(np.float64)   # the plant gets the drives as the kernel gives them
            inputs[k, :N_SENSORS] = y_prev[0]
            if uses_ref:
                inputs[k, N_SENSORS] = x0[k]
            drives[k] = u[0]
        full[0, 0] = x0[k]
        full[0, 1:] = u[0]
        y_prev = np.asarray(plant.step(full), dtype=np.float64)
        if not np.all(np.isfinite(y_prev)):
            raise RuntimeError(f"closed loop of {getattr(controller, 'name', 'controller')} went non-finite at step {k}")
    plant.reset()
    return (inputs, drives) if record else None
