"""Identify the 5-input / 4-output FIR plant from measurement records (the paper's Section 2).

Each record is split in time: the first ``split`` fraction estimates, the rest is held out and
scores each path by NMSE = ||d - y||^2 / ||d - mean(d)||^2 (a fraction). A record that drives a
single input identifies that input's four paths, as in the paper; a record driving several inputs
identifies their paths jointly. Methods:

- ``lms``: the paper's update w <- w + 2 mu e x, sample by sample, for ``epochs`` passes; ``mu``
  defaults to ``LMS_MU_FRACTION / (N * input power)`` (a fraction of the stability bound);
- ``nlms``: w <- w + mu e x / (eps + ||x||^2);
- ``ls``: batch least squares (the optimum of the fit), Cholesky or ``numpy.linalg.lstsq``;
- ``ridge`` (the default, and the shipped ``fir``): least squares with a Tikhonov penalty
  ``RIDGE_REL * trace(Phi^T Phi) / p`` on the taps.

Why ridge: the records excite only 50-60 Hz, so the taps are determined only in that band. Plain
least squares fills the rest with whatever fits the noise: the LS model's actuator-to-sensor gain
reaches 21 V/V at DC and 19 V/V at 500 Hz where the rig's is below 0.25, and sensor feedback on such
a model goes unbounded at tiny gains. LMS started from zero (the paper) never grows the unexcited
directions; ridge is the deterministic form of that minimum-norm behaviour. ``RIDGE_REL = 0.01``
keeps every held-out path NMSE below the paper's 20 % (worst 15 %) and the out-of-band gains below
1.5 V/V (``tests/test_plants.py`` pins both).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from plants.base import INPUT_NAMES, N_INPUTS, N_OUTPUTS, OUTPUT_NAMES
from plants.errors import BadInput

METHODS = ("lms", "nlms", "ls", "ridge")
RIDGE_REL = 0.01
DEFAULT_METHOD = "ridge"
LMS_MU_FRACTION = 0.2
NLMS_MU = 0.05
DEFAULT_EPOCHS = 3
MAX_REGRESSOR_BYTES = 4 * 2**30
"""Largest tapped-delay-line matrix (samples x inputs x taps float64) identify builds: refused above it."""


@dataclass
class Identification:
    """Result: ``weights`` (4, 5, N) V/V; ``nmse`` (4, 5) held-out NMSE per path (NaN where a path
    was not identified); ``seconds`` wall time of the estimation."""

    method: str
    taps: int
    weights: np.ndarray
    nmse: np.ndarray
    seconds: float
    records: list = field(default_factory=list)

    def to_json(self) -> dict:
        paths = []
        for i in range(N_INPUTS):
            for j in range(N_OUTPUTS):
                if np.isfinite(self.nmse[j, i]):
                    paths.append({"input": INPUT_NAMES[i], "output": OUTPUT_NAMES[j], "nmse": float(self.nmse[j, i])})
        return {"method": self.method, "taps": self.taps, "paths": paths, "seconds": self.seconds}


def regressors(x: np.ndarray, taps: int) -> np.ndarray:
    """Tapped-delay-line matrix: x (T, m) -> (T, m*taps), column i*taps + k = x_i(n-k) (zeros before 0)."""
    t, m = x.shape
    out = np.zeros((t, m * taps))
    for i in range(m):
        for k in range(taps):
            out[k:, i * taps + k] = x[:t - k, i]
    return out


def _least_squares(phi: np.ndarray, d: np.ndarray) -> np.ndarray:
    """argmin ||phi w - d||: normal equations by Cholesky (about 6x faster than an SVD on 42000 x 250),
    falling back to ``numpy.linalg.lstsq`` when the Gram matrix is too ill-conditioned for it."""
    from scipy.linalg import LinAlgError, cho_factor, cho_solve

    gram = phi.T @ phi
    try:
        if np.linalg.cond(gram) < 1e6:  # = cond(phi)^2; above it the squared conditioning costs digits
            return cho_solve(cho_factor(gram, check_finite=False), phi.T @ d, check_finite=False)
    except LinAlgError:
        pass
    return np.linalg.lstsq(phi, d, rcond=None)[0]


def nmse(d: np.ndarray, y: np.ndarray) -> np.ndarray:
    """NMSE per column: ||d - y||^2 / ||d - mean(d)||^2 (a fraction)."""
    den = np.sum((d - d.mean(axis=0)) ** 2, axis=0)
    return np.sum((d - y) ** 2, axis=0) / np.where(den > 0, den, np.nan)


def _lms(x: np.ndarray, d: np.ndarray, taps: int, mu: float | None, epochs: int, normalised: bool) -> np.ndarray:
    """Sample-by-sample (N)LMS over the tapped delay line: returns (n_out, m*taps)."""
    phi = regressors(x, taps)
    t = len(phi)
    w = np.zeros((d.shape[1], phi.shape[1]))
    power = float(np.mean(x**2)) * phi.shape[1]
    if mu is None:
        mu = NLMS_MU if normalised else LMS_MU_FRACTION / max(power, 1e-30)
    for _ in range(epochs):
        for n in range(t):
            xn = phi[n]
            e = d[n] - w @ xn
            if normalised:
                w += (mu / (1e-12 + xn @ xn)) * np.outer(e, xn)
            else:
                w += (2 * mu) * np.outer(e, xn)
    return w


def identify(records, taps: int = 50, method: str = DEFAULT_METHOD, mu: float | None = None,
             epochs: int = DEFAULT_EPOCHS, split: float = 0.7, require_all: bool = True) -> Identification:
    """Identify from ``records`` (a list of ``plants.measurements.Measurement`` with inputs named
    x0..x4 and outputs d1..d4). Raises ``BadInput`` on records that cannot identify the plant
    (with ``require_all``, also when some input is never driven)."""
    if method not in METHODS:
        raise BadInput(f"--method {method!r}: accepted {', '.join(METHODS)}")
    if taps < 1:
        raise BadInput(f"--taps must be >= 1, got {taps}")
    if mu is not None and not (math.isfinite(mu) and mu > 0):
        raise BadInput(f"--mu must be a finite step size > 0, got {mu}")
    rates = sorted({float(r.fs_hz) for r in records})
    if len(rates) > 1:
        raise BadInput(f"records have different sampling rates ({', '.join(f'{r:g}' for r in rates)} Hz); "
                       f"one plant needs one rate")
    weights = np.zeros((N_OUTPUTS, N_INPUTS, taps))
    err = np.full((N_OUTPUTS, N_INPUTS), np.nan)
    done = np.zeros(N_INPUTS, bool)
    t0 = time.perf_counter()
    # single-input records first (the paper's procedure), then joint records for what is left
    ordered = sorted(records, key=lambda r: int((np.std(r.inputs, axis=0) > 0).sum()))
    for rec in ordered:
        names = list(rec.input_names)
        missing = [n for n in INPUT_NAMES if n not in names]
        if missing or list(rec.output_names) != list(OUTPUT_NAMES):
            raise BadInput(f"{rec.path}: identification needs inputs x0..x4 and outputs d1..d4 "
                           f"(missing {', '.join(missing) or 'outputs'})")
        x_all = rec.inputs[:, [names.index(n) for n in INPUT_NAMES]]
        driven = [i for i in range(N_INPUTS) if np.std(x_all[:, i]) > 0 and not done[i]]
        if not driven:
            continue
        n_est = int(split * len(x_all))
        if n_est < 4 * taps or len(x_all) - n_est < 2 * taps:
            raise BadInput(f"{rec.path}: {len(x_all)} samples is too short for {taps} taps "
                           f"(need at least {int(np.ceil(6 * taps / min(split, 1 - split)))})")
        nbytes = 8 * len(x_all) * len(driven) * taps
        if nbytes > MAX_REGRESSOR_BYTES:
            raise BadInput(f"{rec.path}: --taps {taps} on {len(x_all)} samples x {len(driven)} input(s) needs a "
                           f"{nbytes / 2**30:.1f} GiB regressor matrix; at most {MAX_REGRESSOR_BYTES / 2**30:g} GiB "
                           f"(fewer taps or a shorter record)")
        x = x_all[:, driven]
        d = rec.outputs
        if method == "ls":
            w = _least_squares(regressors(x[:n_est], taps), d[:n_est]).T
        elif method == "ridge":
            phi = regressors(x[:n_est], taps)
            gram = phi.T @ phi
            lam = RIDGE_REL * np.trace(gram) / gram.shape[0]
            w = np.linalg.solve(gram + lam * np.eye(gram.shape[0]), phi.T @ d[:n_est]).T
        else:
            with np.errstate(over="ignore", invalid="ignore"):  # divergence is refused just below
                w = _lms(x[:n_est], d[:n_est], taps, mu, epochs, normalised=(method == "nlms"))
        if not np.all(np.isfinite(w)):
            raise BadInput(f"{rec.path}: the {method} update diverged (weights not finite); use a smaller --mu")
        w = w.reshape(N_OUTPUTS, len(driven), taps)
        # held-out: predict from the start (full record) and score the last part only
        y = regressors(x, taps) @ w.reshape(N_OUTPUTS, -1).T
        e = nmse(d[n_est:], y[n_est:])
        for k, i in enumerate(driven):
            weights[:, i] = w[:, k]
            err[:, i] = e
            done[i] = True
    if require_all and not done.all():
        raise BadInput("records do not drive input(s) " + ", ".join(INPUT_NAMES[i] for i in np.flatnonzero(~done)))
    return Identification(method, taps, weights, err, time.perf_counter() - t0,
                          [str(r.path) for r in records])


def shipped_records():
    """Load the shipped rig records (``plants/data/rig_x*.npz``)."""
    from plants.measurements import load_measurement
    from plants.record import record_files

    return [load_measurement(p) for p in record_files()]


def identify_shipped(method: str = DEFAULT_METHOD, taps: int = 50, **kw) -> Identification:
    """Identify from the shipped rig records."""
    return identify(shipped_records(), taps=taps, method=method, **kw)
