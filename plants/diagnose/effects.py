"""Candidate model augmentations, one per physical effect the model may lack.

Each candidate is fitted on the estimation part only (its free parameters, e.g. a delay, a resonance
frequency and damping, a clipping level or a tone frequency, are chosen by least squares there) and
returned as a list of blocks; the loop then judges every candidate on the validation part.

Kinds and where they act (the contract's names):
- ``delay`` (input i): the input's FIR window starts ``samples`` later.
- ``resonance`` (input i): a lightly damped second-order filter of the input (``frequency_hz``,
  ``damping``), whose response outlasts the FIR window.
- ``saturation`` (input i): the input is clipped at ``level`` volts before the dynamics.
- ``cubic`` / ``even``: ``where`` = ``input`` (FIR of u^3 / u^2: a static nonlinearity before the
  dynamics), ``output`` (a static function of the model's prediction: after the dynamics) or
  ``feedback`` (FIR of the past output y^3 / y^2: a restoring force inside the dynamics, e.g. a hardening
  spring; evaluated by free-run simulation).
- ``tone`` (outputs): a sine of ``frequency_hz`` no input explains; ``offset`` (outputs): a constant
  and a linear drift.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import scipy.ndimage
import scipy.optimize
import scipy.signal

from plants.diagnose.fit import Block, Fitter, Model


@dataclass
class Candidate:
    """A model augmentation: its kind, the input or outputs it acts on, its parameters and blocks."""

    kind: str
    blocks: list[Block]
    params: dict
    input: int | None = None
    per_output: bool = False
    related_tests: tuple[str, ...] = ()
    model: Model | None = None
    extra: dict = field(default_factory=dict)


def _lin_block(blocks: list[Block], i: int) -> Block | None:
    for b in blocks:
        if b.kind == "fir" and b.inp == i and b.how in ("lin", "clip"):
            return b
    return None


def delay_candidate(fitter: Fitter, blocks: list[Block], i: int, taps: int, extra: int) -> Candidate | None:
    """Estimate a long impulse response of input i (taps + extra lags) and move the FIR window to its
    onset: the first lag whose energy reaches 5 % of the peak (summed over outputs)."""
    lin = _lin_block(blocks, i)
    if lin is None:
        return None
    others = [b for b in blocks if b is not lin]
    long_b = replace(lin, start=0, ntaps=lin.start + taps + extra)
    model = fitter.fit(others + [long_b])
    energy = np.zeros(long_b.ntaps)
    for o in range(fitter.rec.Y.shape[1]):
        h = model.coefs[o].get(long_b.key)
        if h is not None and np.any(h):
            energy += h * h / np.sum(h * h)
    if not np.any(energy):
        return None
    onset = int(np.argmax(energy >= 0.05 * energy.max()))
    if onset <= lin.start:
        return None
    new = replace(lin, start=onset, ntaps=taps)
    return Candidate("delay", others + [new], {"samples": onset}, input=i, related_tests=("xcorr", "coherence"))


def n_est_pow2(n: int) -> int:
    """Largest power of two not above n / 8 (at least 32): a Welch segment length."""
    return int(2 ** int(np.floor(np.log2(max(32, n // 8)))))


def _long_response(fitter: Fitter, blocks: list[Block], i: int, ntaps: int) -> tuple[Block, Model] | None:
    """Refit with input i's linear FIR stretched to ``ntaps`` lags; returns the long block and model."""
    lin = _lin_block(blocks, i)
    if lin is None:
        return None
    others = [b for b in blocks if b is not lin]
    long_b = replace(lin, start=0, ntaps=ntaps)
    return long_b, fitter.fit(others + [long_b])


def resonance_candidate(fitter: Fitter, blocks: list[Block], i: int, taps: int, extra: int) -> Candidate | None:
    """A mode whose response outlasts the FIR window: its frequency is the spectral peak of the part of
    a longer impulse response of input i (taps + extra lags) beyond the window; then damping and
    frequency by least squares on the estimation part (a grid, then a bounded refinement)."""
    rec = fitter.rec
    got = _long_response(fitter, blocks, i, taps + extra)
    if got is None:
        return None
    long_b, model = got
    nfft = 1 << int(np.ceil(np.log2(16 * extra)))
    spec = np.zeros(nfft // 2 + 1)
    for o in range(rec.Y.shape[1]):
        h = model.coefs[o].get(long_b.key)
        if h is None:
            continue
        tail = h[taps:]
        if np.any(tail):
            spec += np.abs(np.fft.rfft(tail, nfft)) ** 2 / np.sum(h * h)
    # weight by the input's spectrum: the output power the missing tail produces (where the input
    # has little power, the long FIR is poorly determined and its tail is noise)
    fu, pu = scipy.signal.welch(rec.U[rec.est, i], rec.fs_hz, nperseg=min(1024, n_est_pow2(rec.n_est)))
    spec = spec * np.interp(np.fft.rfftfreq(nfft, 1 / rec.fs_hz), fu, pu)
    spec[0] = 0
    k = int(np.argmax(spec[:-1]))
    if k == 0:
        return None
    f0 = float(k * rec.fs_hz / nfft)
    df = rec.fs_hz / (4 * extra)

    def cost(fz):
        fr = float(np.clip(fz[0], df / 2, rec.fs_hz / 2 - df / 2))
        lz = float(np.clip(fz[1], -4.0, 0.0))
        return fitter.sse(blocks, Block("resonator", inp=i, freq_hz=float(fr), damping=float(10 ** lz)))

    grid = [(f0 + d * df, lz) for d in (-0.5, 0.0, 0.5) for lz in np.linspace(-3.3, -0.7, 7)]
    best = min(grid, key=cost)
    res = scipy.optimize.minimize(cost, np.array(best), method="Nelder-Mead",
                                  options={"xatol": 1e-3, "fatol": 1e-7, "maxfev": 60,
                                           "initial_simplex": [best, (best[0] + df / 4, best[1]),
                                                               (best[0], best[1] + 0.15)]})
    fr, lz = (res.x if res.fun < cost(best) else best)
    fr = float(np.clip(fr, df / 2, rec.fs_hz / 2 - df / 2))
    lz = float(np.clip(lz, -4.0, 0.0))
    b = Block("resonator", inp=i, freq_hz=fr, damping=float(10 ** lz))
    return Candidate("resonance", blocks + [b], {"frequency_hz": fr, "damping": float(10 ** lz)}, input=i,
                     related_tests=("coherence", "xcorr"))


def saturation_candidate(fitter: Fitter, blocks: list[Block], i: int) -> Candidate | None:
    """Clip input i at a level chosen by least squares on the estimation part."""
    lin = _lin_block(blocks, i)
    if lin is None:
        return None
    others = [b for b in blocks if b is not lin]
    absu = np.abs(fitter.rec.U[fitter.rec.est, i])

    def cost(level):
        return fitter.sse(others, replace(lin, how="clip", level=float(level)))

    qs = np.quantile(absu, [0.3, 0.5, 0.7, 0.8, 0.9, 0.95, 0.99])
    costs = [cost(q) for q in qs]
    j = int(np.argmin(costs))
    lo, hi = qs[max(0, j - 1)], qs[min(len(qs) - 1, j + 1)]
    if hi > lo:
        r = scipy.optimize.minimize_scalar(cost, bounds=(lo, hi), method="bounded", options={"maxiter": 8})
        level = float(r.x) if r.fun < costs[j] else float(qs[j])
    else:
        level = float(qs[j])
    new = replace(lin, how="clip", level=level)
    return Candidate("saturation", others + [new], {"level": level}, input=i,
                     related_tests=("amplitude_variance", "input_cube"))


def input_power_candidate(blocks: list[Block], i: int, kind: str) -> Candidate | None:
    lin = _lin_block(blocks, i)
    if lin is None:
        return None
    how = "cube" if kind == "cubic" else "sq"
    b = replace(lin, how=how, level=None)
    return Candidate(kind, blocks + [b], {"where": "input"}, input=i,
                     related_tests=("input_cube" if how == "cube" else "input_square",))


def output_power_candidate(blocks: list[Block], base: np.ndarray, kind: str, step: int) -> Candidate:
    """A static power of the current model's prediction (base: (T, n_out)), one block per output."""
    how = "cube" if kind == "cubic" else "sq"
    new = [Block("static", out=o, how=how, tag=f"step{step}", base=base[:, o]) for o in range(base.shape[1])]
    return Candidate(kind, blocks + new, {"where": "output"}, per_output=True,
                     related_tests=("prediction_cube" if how == "cube" else "prediction_square",))


def feedback_power_candidate(blocks: list[Block], n_out: int, taps: int, kind: str) -> Candidate:
    """An FIR of the past output's power y^3 / y^2 per output: a restoring force inside the dynamics."""
    how = "cube" if kind == "cubic" else "sq"
    new = [Block("feedback", out=o, how=how, start=1, ntaps=taps) for o in range(n_out)]
    return Candidate(kind, blocks + new, {"where": "feedback"}, per_output=True,
                     related_tests=("output_cube" if how == "cube" else "output_square",))


def tone_candidate(fitter: Fitter, blocks: list[Block], residual_est: np.ndarray) -> Candidate | None:
    """The strongest spectral line of the estimation residual that no input carries, its frequency
    refined by least squares on the estimation part."""
    rec = fitter.rec
    n = residual_est.shape[0]
    nfft = 1 << int(np.ceil(np.log2(4 * n)))
    win = np.hanning(n)
    spec = np.zeros(nfft // 2 + 1)
    for o in range(residual_est.shape[1]):
        r = residual_est[:, o] - residual_est[:, o].mean()
        p = np.abs(np.fft.rfft(r * win, nfft)) ** 2
        spec += p / (scipy.ndimage.median_filter(p, size=127, mode="nearest") + 1e-300)
    freqs = np.fft.rfftfreq(nfft, 1 / rec.fs_hz)
    for i in range(rec.U.shape[1]):  # leave out what an input carries
        pu = np.abs(np.fft.rfft((rec.U[rec.est, i] - rec.U[rec.est, i].mean()) * win, nfft)) ** 2
        local = scipy.ndimage.median_filter(pu, size=127, mode="nearest") + 1e-300
        spec[scipy.ndimage.maximum_filter1d((pu / local > 100).astype(np.uint8), 9) > 0] = 0
    spec[freqs < 3 * rec.fs_hz / n] = 0
    k = int(np.argmax(spec))
    if spec[k] <= 0:
        return None
    f0 = float(freqs[k])
    step = rec.fs_hz / nfft

    n_idx = np.arange(n) / rec.fs_hz
    r_all = residual_est - residual_est.mean(axis=0)

    def cost(fr):  # residual power left after removing the sine of frequency fr from every output
        A = np.column_stack([np.sin(2 * np.pi * fr * n_idx), np.cos(2 * np.pi * fr * n_idx)])
        coef, *_ = np.linalg.lstsq(A, r_all, rcond=None)
        return float(np.sum((r_all - A @ coef) ** 2 / np.sum(r_all ** 2, axis=0)))

    r = scipy.optimize.minimize_scalar(cost, bounds=(f0 - 2 * step, f0 + 2 * step), method="bounded",
                                       options={"xatol": step / 200})
    fr = float(r.x)
    return Candidate("tone", blocks + [Block("tone", freq_hz=fr)], {"frequency_hz": fr}, per_output=True,
                     related_tests=("line",))


def offset_candidate(blocks: list[Block]) -> Candidate:
    return Candidate("offset", blocks + [Block("offset")], {}, per_output=True, related_tests=("mean", "drift"))
