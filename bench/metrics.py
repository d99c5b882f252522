"""The paper's scores: RMS per sensor and its reduction, PSD peaks at the tones and their
reduction, NMSE. PSD: Welch, Hann window, 4096-sample segments, 50 % overlap, V^2/Hz; a peak is
the PSD maximum within +-0.5 Hz of the tone (noise-like scenarios: the maximum within the band).
reduction_pct = 100 * (1 - controlled / uncontrolled)."""
from __future__ import annotations

import numpy as np
from scipy.signal import welch

WELCH_NPERSEG = 4096
PEAK_HALF_WIDTH_HZ = 0.5


def rms(x: np.ndarray, axis: int = -2) -> np.ndarray:
    """Root mean square along the time axis (default: (..., T, channels) -> (..., channels))."""
    return np.sqrt(np.mean(np.square(x), axis=axis))


def reduction_pct(uncontrolled, controlled) -> np.ndarray:
    """100 * (1 - controlled / uncontrolled)."""
    u = np.asarray(uncontrolled, dtype=float)
    c = np.asarray(controlled, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        return 100.0 * (1.0 - c / u)


def psd(x: np.ndarray, fs_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Welch PSD along time: x (T, C) V -> (freqs (F,) Hz, P (F, C) V^2/Hz)."""
    nper = min(WELCH_NPERSEG, x.shape[0])
    # time made the contiguous last axis first: Welch along it is ~2x faster than along a strided axis 0
    xt = np.ascontiguousarray(np.moveaxis(np.asarray(x), 0, -1))
    f, p = welch(xt, fs=fs_hz, window="hann", nperseg=nper, noverlap=nper // 2, axis=-1, scaling="density")
    return f, np.moveaxis(p, -1, 0)


def peak_in(freqs: np.ndarray, p: np.ndarray, lo_hz: float, hi_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Per channel: (max PSD in [lo, hi], its frequency)."""
    sel = (freqs >= lo_hz) & (freqs <= hi_hz)
    if not sel.any():  # band narrower than a bin: take the nearest bin
        sel = np.abs(freqs - 0.5 * (lo_hz + hi_hz)) == np.min(np.abs(freqs - 0.5 * (lo_hz + hi_hz)))
    f_sel, p_sel = freqs[sel], p[sel]
    k = np.argmax(p_sel, axis=0)
    return p_sel[k, np.arange(p.shape[1])], f_sel[k]


def psd_peaks(unc: np.ndarray, ctl: np.ndarray, fs_hz: float, tones_hz=(), band_hz=(50.0, 60.0)) -> list[dict]:
    """The contract's ``psd_peaks`` list for one run: unc, ctl (T, 4) V."""
    n_ch = unc.shape[1]
    f, p = psd(np.concatenate([unc, ctl], axis=1), fs_hz)   # one Welch call for both runs
    pu, pc = p[:, :n_ch], p[:, n_ch:]
    out = []
    n_sensors = unc.shape[1]
    if tones_hz:
        for s in range(n_sensors):
            for tone in tones_hz:
                lo, hi = tone - PEAK_HALF_WIDTH_HZ, tone + PEAK_HALF_WIDTH_HZ
                vu, _ = peak_in(f, pu[:, [s]], lo, hi)
                vc, _ = peak_in(f, pc[:, [s]], lo, hi)
                out.append(_peak(s, float(tone), vu[0], vc[0]))
    else:
        vu, fu = peak_in(f, pu, *band_hz)
        vc, _ = peak_in(f, pc, *band_hz)
        for s in range(n_sensors):
            out.append(_peak(s, float(fu[s]), vu[s], vc[s]))
    return out


def _peak(sensor_index: int, freq_hz: float, unc: float, ctl: float) -> dict:
    return {"sensor": sensor_index + 1, "freq_hz": freq_hz, "uncontrolled": float(unc),
            "controlled": float(ctl), "reduction_pct": float(reduction_pct(unc, ctl))}


def nmse(reference: np.ndarray, estimate: np.ndarray, axis: int = 0) -> np.ndarray:
    """||reference - estimate||^2 / ||reference - mean(reference)||^2, per channel (a fraction)."""
    r = np.asarray(reference, dtype=float)
    e = np.asarray(estimate, dtype=float)
    den = np.sum((r - r.mean(axis=axis, keepdims=True)) ** 2, axis=axis)
    return np.sum((r - e) ** 2, axis=axis) / den


def summary(result: dict) -> dict:
    """Headline numbers of one evaluation result: worst/mean PSD-peak and RMS reductions (%)."""
    peaks = [p["reduction_pct"] for p in result["psd_peaks"]]
    rr = result["rms"]["reduction_pct"]
    return {"worst_peak_pct": float(np.min(peaks)), "mean_peak_pct": float(np.mean(peaks)),
            "worst_rms_pct": float(np.min(rr)), "mean_rms_pct": float(np.mean(rr))}
