"""Synthetic measurements with one undeclared effect each (for testing ``avcbench diagnose``).

:func:`make_record` draws a random stable multi-input multi-output linear plant (every path a sum of
damped modes whose impulse response dies out within about 40 samples), drives it with random noise,
adds exactly one effect of the given kind (or none: a clean record) and white sensor noise, and
returns the :class:`~plants.measurements.Measurement` and the truth (which the diagnosis must find
without being told). Everything is seeded.
"""
from __future__ import annotations

import numpy as np
import scipy.signal

from plants.measurements import Measurement

KINDS = ("delay", "resonance", "cubic", "even", "saturation", "tone", "offset")


def _random_path(rng: np.random.Generator, length: int = 40) -> np.ndarray:
    """A random impulse response (length,) from one or two damped modes, unit energy."""
    n = np.arange(length)
    h = np.zeros(length)
    for _ in range(rng.integers(1, 3)):
        radius = rng.uniform(0.6, 0.85)
        w = rng.uniform(0.2, 2.5)
        h += rng.normal() * radius ** n * np.cos(w * n + rng.uniform(0, np.pi))
    return h / np.sqrt(np.sum(h * h))


def _drive(rng: np.random.Generator, T: int, colored: bool) -> np.ndarray:
    u = rng.standard_normal(T)
    if colored:
        b, a = scipy.signal.butter(2, rng.uniform(0.3, 0.7))
        u = scipy.signal.lfilter(b, a, u)
        u /= u.std()
    return u


def _duffing_outputs(rng, drive: np.ndarray, k3: float) -> np.ndarray:
    """One Duffing-like oscillator per output, discretised: x[k+1] = A x[k] + B (f[k] - k3 y[k]^3),
    y = C x, with f the output's linear drive (T,). Returns y (T,)."""
    w0 = rng.uniform(0.3, 0.5)
    zeta = rng.uniform(0.3, 0.4)
    A, B, C, _, _ = scipy.signal.cont2discrete((np.array([[0, 1], [-w0 * w0, -2 * zeta * w0]]),
                                                np.array([[0], [1.0]]), np.array([[1.0, 0]]), np.zeros((1, 1))),
                                               1.0, method="zoh")
    scale = 1.0 / (w0 * w0)  # static gain of the linear part
    x = np.zeros(2)
    y = np.empty(drive.shape[0])
    for k in range(drive.shape[0]):
        y[k] = C[0] @ x / scale
        x = A @ x + B[:, 0] * (drive[k] - k3 * y[k] ** 3)
    return y


def make_record(kind: str | None = None, strength: float = 1.0, n_in: int = 2, n_out: int = 2,
                fs_hz: float = 1000.0, seconds: float = 20.0, noise: float = 0.02, seed: int = 0,
                where: str | None = None, colored: bool | None = None) -> tuple[Measurement, dict]:
    """A measurement with one undeclared effect.

    Args:
        kind: one of :data:`KINDS`, or None for a clean (linear + white noise) record.
        strength: size of the effect, 1 = clearly visible (about 10 to 50 % of the output power).
        n_in, n_out: channel counts; fs_hz: sampling rate; seconds: duration.
        noise: white sensor noise standard deviation relative to each output's standard deviation.
        where: for ``cubic`` / ``even``: ``input`` | ``output`` | ``feedback`` (cubic only);
            defaults ``feedback`` for cubic and ``input`` for even.
        colored: low-pass filtered drive (default: drawn at random).

    Returns:
        (Measurement with inputs x0.. (T, n_in) and outputs d1.. (T, n_out), truth dict with ``kind``,
        ``input`` / ``channels`` and ``params``).
    """
    if kind is not None and kind not in KINDS:
        raise ValueError(f"kind {kind!r}: one of {', '.join(KINDS)} or None")
    rng = np.random.default_rng(seed)
    T = int(round(seconds * fs_hz))
    if colored is None:
        colored = bool(rng.integers(0, 2))
    U = np.column_stack([_drive(rng, T, colored) for _ in range(n_in)])
    H = [[_random_path(rng) for _ in range(n_in)] for _ in range(n_out)]
    truth: dict = {"kind": kind, "params": {}}
    U_eff = U.copy()  # what the dynamics see
    extra_path = None
    if kind == "saturation":
        level = float(1.5 / max(strength, 1e-3))
        U_eff[:, 0] = np.clip(U[:, 0], -level, level)
        truth.update(input="x0", params={"level": level})
    elif kind == "cubic" and (where or "feedback") == "input":
        U_eff[:, 0] = U[:, 0] + 0.15 * strength * U[:, 0] ** 3
        truth.update(input="x0", params={"where": "input"})
    elif kind == "even" and (where or "input") == "input":
        U_eff[:, 0] = U[:, 0] + 0.4 * strength * (U[:, 0] ** 2 - 1)
        truth.update(input="x0", params={"where": "input"})
    elif kind == "delay":
        samples = int(round(40 + 40 * strength))
        for o in range(n_out):
            H[o][0] = np.concatenate([np.zeros(samples), H[o][0]])
        truth.update(input="x0", params={"samples": samples})
    elif kind == "resonance":
        f_r = float(rng.uniform(0.05, 0.4) * fs_hz / 2)
        zeta = 0.01
        w0 = 2 * np.pi * f_r / fs_hz
        r = np.exp(-zeta * w0)
        b, a = [1.0], [1.0, -2 * r * np.cos(w0), r * r]
        g = np.sqrt(np.sum(scipy.signal.lfilter(b, a, np.r_[1.0, np.zeros(4095)]) ** 2))
        extra_path = (b, a, 0.7 * strength / g)
        truth.update(input="x0", params={"frequency_hz": f_r, "damping": zeta})

    Y_lin = np.zeros((T, n_out))
    for o in range(n_out):
        for i in range(n_in):
            Y_lin[:, o] += scipy.signal.lfilter(H[o][i], [1.0], U_eff[:, i])
        if extra_path is not None:
            b, a, gain = extra_path
            Y_lin[:, o] += gain * rng.choice([-1, 1]) * scipy.signal.lfilter(b, a, U_eff[:, 0])
    sd = Y_lin.std(axis=0)
    Y = Y_lin / sd  # unit-variance linear outputs
    channels = [f"d{o + 1}" for o in range(n_out)]
    t = np.arange(T) / fs_hz
    if kind == "cubic" and (where or "feedback") == "feedback":
        for o in range(n_out):
            Y[:, o] = _duffing_outputs(rng, Y[:, o], k3=0.3 * strength)
            Y[:, o] /= Y[:, o].std()
        truth.update(channels=channels, params={"where": "feedback"})
    elif kind == "cubic" and where == "output":
        Y = Y + 0.15 * strength * Y ** 3
        truth.update(channels=channels, params={"where": "output"})
    elif kind == "even" and where == "output":
        Y = Y + 0.3 * strength * Y ** 2
        truth.update(channels=channels, params={"where": "output"})
    elif kind == "tone":
        f_t = float(rng.uniform(0.05, 0.9) * fs_hz / 2)
        touched = sorted(rng.choice(n_out, size=max(1, n_out // 2), replace=False).tolist())
        for o in touched:
            Y[:, o] += 0.5 * strength * np.sin(2 * np.pi * f_t * t + rng.uniform(0, 2 * np.pi))
        truth.update(channels=[channels[o] for o in touched], params={"frequency_hz": f_t})
    elif kind == "offset":
        touched = sorted(rng.choice(n_out, size=max(1, n_out // 2), replace=False).tolist())
        for o in touched:
            Y[:, o] += strength * (0.5 + 0.5 * t / t[-1])
        truth.update(channels=[channels[o] for o in touched], params={})
    Y = Y + noise * rng.standard_normal(Y.shape)
    m = Measurement(path=f"<synth {kind or 'clean'} seed={seed}>", inputs=U, outputs=Y,
                    input_names=[f"x{i}" for i in range(n_in)], output_names=channels, fs_hz=float(fs_hz))
    return m, truth
