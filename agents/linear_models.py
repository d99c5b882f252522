"""Shared pieces of the classical baselines (``fxlms``, ``fxlms-fb``, ``lqr``, ``lqg``, ``bound``).

- ``parse_options``: the options dict of a ``DesignContext`` checked against a table of defaults
  (unknown keys and wrong types are refused with ``BadInput``, as python-control refuses kwargs).
- ``History``: a batched ring buffer, newest sample first, read as one contiguous window (the FIR
  plant's double-write trick: no roll, no copy).
- ``check_fir_model`` / ``secondary_paths``: the design model's taps (4, 5, N) and its secondary
  paths x1..x4 -> d1..d4 as (4 sensors, 4 actuators, N).
- ``plant_responses``: exact responses of a *linear* plant (any member of the family) to the
  exciter and to each actuator driven alone with the same signal: the primary disturbance and the
  filtered references of the Wiener problem, without truncating any impulse response.
- ``wiener_feedforward``: the multichannel causal Wiener (least-squares) feed-forward filters.

Loop convention (``agents.base``): at sample n the controller sees y(n-1) and x0(n) and returns
u(n); the plant answers y(n) = P x0 (n) + S u (n) (both with their own feed-through tap).
"""
from __future__ import annotations

from typing import Any

import numpy as np

from agents.base import N_ACTUATORS, N_SENSORS
from plants.errors import BadInput


# -- options ------------------------------------------------------------------------------------
def parse_options(controller: str, options: dict | None, defaults: dict[str, Any]) -> dict[str, Any]:
    """Merge ``options`` into ``defaults``; refuse unknown keys and values of the wrong kind.

    Values given as strings (from a command line ``--option key=value``) are converted to the
    default's type: ``"true"/"false"/"1"/"0"`` for booleans, numbers for floats and ints."""
    out = dict(defaults)
    for key, value in (options or {}).items():
        if key not in defaults:
            raise BadInput(f"{controller}: unknown option {key!r}; accepted: {', '.join(sorted(defaults))}")
        ref = defaults[key]
        try:
            if isinstance(ref, bool):
                if isinstance(value, str):
                    low = value.strip().lower()
                    if low not in ("true", "false", "1", "0", "yes", "no"):
                        raise ValueError
                    value = low in ("true", "1", "yes")
                elif not isinstance(value, (bool, np.bool_, int)) or value not in (0, 1):
                    raise ValueError
                value = bool(value)
            elif isinstance(ref, int):
                if isinstance(value, float) and not float(value).is_integer():
                    raise ValueError
                value = int(value)
            elif isinstance(ref, float):
                value = float(value)
                if not np.isfinite(value):
                    raise ValueError
            elif isinstance(ref, str):
                value = str(value)
        except (TypeError, ValueError):
            raise BadInput(f"{controller}: option {key}={value!r} must be a {type(ref).__name__}") from None
        out[key] = value
    return out


def require(cond: bool, message: str) -> None:
    """Raise ``BadInput(message)`` unless ``cond``."""
    if not cond:
        raise BadInput(message)


# -- ring buffer ----------------------------------------------------------------------------------
class History:
    """B rows of the last ``length`` samples of a feature array of shape ``feature_shape``.

    ``push(v)`` with v (B, *lead_shape, *feature_shape); ``window()`` -> (B, *lead_shape, length,
    *feature_shape), time index 0 the newest sample (a view, valid until the next push). ``lead_shape``
    puts channels before time, which lets a batched matmul contract over them with the time-and-feature
    block contiguous. The buffer holds ``RING`` windows: a push writes one sample, and once every
    (RING - 1) * length pushes the newest length - 1 samples are block-copied to the far end (the FIR
    plant's scheme), so the window is always contiguous without writing every sample twice."""

    RING = 8

    def __init__(self, batch_size: int, length: int, feature_shape=(), dtype=np.float64, lead_shape=()):
        self.length = int(length)
        self.shape = tuple(feature_shape)
        self._lead = (slice(None),) * (1 + len(tuple(lead_shape)))
        self._rows = self.RING * self.length
        self._buf = np.zeros((batch_size,) + tuple(lead_shape) + (self._rows,) + self.shape, dtype=dtype)
        self._pos = self._rows - self.length

    def clear(self) -> None:
        self._buf[:] = 0
        self._pos = self._rows - self.length

    def push(self, v: np.ndarray) -> None:
        pos = self._pos - 1
        if pos < 0:
            keep = self.length - 1
            lead = self._lead
            self._buf[lead + (slice(self._rows - keep, self._rows),)] = self._buf[lead + (slice(0, keep),)]
            pos = self._rows - self.length
        self._pos = pos
        self._buf[self._lead + (pos,)] = v

    def oldest(self) -> np.ndarray:
        """The sample that the next push drops out of the window."""
        return self._buf[self._lead + (self._pos + self.length - 1,)]

    def window(self) -> np.ndarray:
        return self._buf[self._lead + (slice(self._pos, self._pos + self.length),)]


# -- design models ----------------------------------------------------------------------------------
def check_fir_model(weights, what: str = "design model") -> np.ndarray:
    """Validate FIR taps (4 sensors, 5 inputs, N): finite, right shape. Returns float64 (4, 5, N)."""
    w = np.asarray(weights, dtype=np.float64)
    require(w.ndim == 3 and w.shape[:2] == (N_SENSORS, 1 + N_ACTUATORS) and w.shape[2] >= 1,
            f"{what}: FIR taps must have shape (4, 5, N), got {tuple(w.shape)}")
    require(bool(np.all(np.isfinite(w))), f"{what}: FIR taps hold NaN or inf")
    return w


def check_secondary(s_hat, what: str = "secondary-path estimate") -> np.ndarray:
    """Validate secondary-path taps (4 sensors, 4 actuators, N). Returns float64."""
    s = np.asarray(s_hat, dtype=np.float64)
    require(s.ndim == 3 and s.shape[:2] == (N_SENSORS, N_ACTUATORS) and s.shape[2] >= 1,
            f"{what}: taps must have shape (4 sensors, 4 actuators, N), got {tuple(s.shape)}")
    require(bool(np.all(np.isfinite(s))), f"{what}: taps hold NaN or inf")
    require(bool(np.any(s != 0)), f"{what}: all taps are zero (no actuator reaches any sensor)")
    return s


def design_weights(model: str) -> np.ndarray:
    """The design model's FIR taps (4, 5, N) for ``DesignContext.model``."""
    from plants.registry import design_model_weights

    return check_fir_model(design_model_weights(model), f"design model {model!r}")


def secondary_paths(weights: np.ndarray) -> np.ndarray:
    """(4, 5, N) FIR taps -> secondary paths x1..x4 -> d1..d4 as (4 sensors, 4 actuators, N)."""
    return check_secondary(check_fir_model(weights)[:, 1:, :])


# -- exact responses of a linear plant ----------------------------------------------------------------
def plant_responses(plant, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Responses of a linear plant to one reference signal, from rest.

    plant: a ``plants.base.Plant`` with ``linear`` True and batch size 1 (or B matching x0).
    x0: (B, T) V. Returns d (B, T, 4), the sensors with the exciter driven by x0 and actuators off,
    and r (B, T, 4 actuators, 4 sensors): r[..., a, j] the sensor j response to actuator a driven
    by x0 alone (the filtered reference of the Wiener problem)."""
    b, t = x0.shape
    drive = np.zeros((b, t, 5))
    r = np.empty((b, t, N_ACTUATORS, N_SENSORS))
    drive[:, :, 0] = x0
    plant.reset()
    d = plant.simulate(drive)
    for a in range(N_ACTUATORS):
        drive[:] = 0
        drive[:, :, 1 + a] = x0
        plant.reset()
        r[:, :, a, :] = plant.simulate(drive)
    plant.reset()
    return d, r


def wiener_normal_equations(d: np.ndarray, r: np.ndarray, taps: int, start: int = 0):
    """The normal equations of ``wiener_feedforward``'s least-squares problem, accumulated over the
    records: (G (m, m), H (m, C), dd (C,), count) with m = taps * 4, for d (B, T, 4, C) and r as there."""
    nb, t, _, nc = d.shape
    m = taps * N_ACTUATORS
    g = np.zeros((m, m))
    h = np.zeros((m, nc))
    dd = np.zeros(nc)
    count = 0
    chunk = 2048
    for row in range(nb):
        pad = np.concatenate([np.zeros((taps - 1,) + r.shape[2:]), r[row]], axis=0)
        for s0 in range(start, t, chunk):
            s1 = min(t, s0 + chunk)
            # lag[n, k, a, j] = r[n - k, a, j]
            lag = np.stack([pad[s0 + taps - 1 - k:s1 + taps - 1 - k] for k in range(taps)], axis=1)
            phi = np.moveaxis(lag, 3, 1).reshape(-1, m)   # rows (n, j), columns (k, a)
            target = d[row, s0:s1].reshape(-1, nc)
            g += phi.T @ phi
            h += phi.T @ target
            dd += np.einsum("ic,ic->c", target, target)
            count += target.shape[0]
    return g, h, dd, count


def wiener_solve(g: np.ndarray, h: np.ndarray, dd: np.ndarray, count: int, ridge: float):
    """Solve the normal equations with a ridge ``ridge`` (relative to the mean diagonal of G):
    (w (m, C), mean-square residual per sample and sensor (C,), V^2)."""
    m = g.shape[0]
    lam = ridge * max(np.trace(g) / m, 1e-300)
    w = -np.linalg.solve(g + lam * np.eye(m), h)                       # (m, C)
    resid = dd + 2 * np.einsum("mc,mc->c", h, w) + np.einsum("mc,mn,nc->c", w, g, w)
    return w, np.maximum(resid, 0.0) / max(count, 1)


def wiener_feedforward(d: np.ndarray, r: np.ndarray, taps: int, start: int = 0,
                       ridge: float = 1e-10) -> tuple[np.ndarray, np.ndarray]:
    """Multichannel causal Wiener filters by least squares.

    Minimise sum_{n >= start} ||d(n) + sum_a sum_k w[k, a] r[n - k, a, :]||^2 over the FIR filters
    w (taps, 4 actuators) that map the reference to the drives, u_a(n) = sum_k w[k, a] x0(n - k).
    d: (B, T, 4) primary disturbance, or (B, T, 4, C) for C problems sharing the same references;
    r: (B, T, 4, 4) filtered references (``plant_responses``); the B records are pooled. ``ridge``
    is relative to the mean diagonal of the normal matrix.
    Returns (w (taps, 4) [or (taps, 4, C)], the least-squares mean-square residual per sample and
    sensor, V^2 [per problem])."""
    multi = d.ndim == 4
    dm = d if multi else d[..., None]
    nc = dm.shape[3]
    w, resid = wiener_solve(*wiener_normal_equations(dm, r, taps, start), ridge)
    w = w.reshape(taps, N_ACTUATORS, nc)
    return (w, resid) if multi else (w[..., 0], float(resid[0]))


# -- a regularised band inverse of the secondary paths (the FxLMS preconditioner) -------------------
def design_band_inverse(s_hat: np.ndarray, taps: int = 48, delay: int = 10, band_hz=(50.0, 60.0),
                        ridge: float = 1e-4, white_fraction: float = 0.05, fs_hz: float = 1000.0,
                        seconds: float = 4.0, seed: int = 0) -> np.ndarray:
    """FIR matrix T (4 actuators, 4 channels, taps) with s_hat * T ~ z^-delay I over ``band_hz``.

    Least squares on a design record: each channel is driven by band-limited noise in ``band_hz``
    plus ``white_fraction`` (RMS ratio) of white noise, so T is regularised out of band too;
    ``ridge`` (relative, see ``wiener_feedforward``) bounds its gain along the weak directions of
    s_hat. Used as a fixed pre-filter u = T * u' in front of the secondary paths, it makes the
    composite path nearly a pure delay, so every mode of an FxLMS converges at the same rate."""
    from scipy.signal import butter, lfilter, sosfilt

    s = check_secondary(s_hat)
    n = int(round(seconds * fs_hz))
    rng = np.random.default_rng([seed, 0x1A7])
    sos = butter(4, list(band_hz), btype="bandpass", fs=fs_hz, output="sos")
    v = sosfilt(sos, rng.standard_normal(n + 2000))[2000:]
    v /= np.std(v)
    v += white_fraction * rng.standard_normal(n)
    # filtered references r[n, a, j] = (s_ja * v)(n)
    r = np.stack([np.stack([lfilter(s[j, a], [1.0], v) for j in range(N_SENSORS)], axis=-1)
                  for a in range(N_ACTUATORS)], axis=1)[None]
    target = np.concatenate([np.zeros(delay), v[:n - delay]])
    d = np.zeros((1, n, N_SENSORS, N_SENSORS))
    for c in range(N_SENSORS):
        d[0, :, c, c] = -target
    w, _ = wiener_feedforward(d, r, taps, start=taps + s.shape[2], ridge=ridge)   # (taps, 4a, 4c)
    return np.ascontiguousarray(np.transpose(w, (1, 2, 0)))


def compose_paths(s_hat: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The composite FIR path (s_hat * T)[j, c] = sum_a s_hat[j, a] * T[a, c]: (4, 4, N + taps - 1)."""
    from scipy.signal import fftconvolve

    return np.einsum("jakm->jkm", fftconvolve(s_hat[:, :, None, :], t[None, :, :, :], axes=3))
