"""Exciter scenarios: the drive x0(n), in volts, that shakes the plant.

Names (``--scenario``): ``sim1`` (52 + 55 + 58 Hz: Simulation #1 / Experiment #1), ``exp2``
(53 + 56 + 59 Hz), ``exp3`` (53 + 56 + 59 Hz, other amplitudes), ``noise`` (random narrow-band
50-60 Hz, the training signal), ``tones:F1,F2,...[@A1,A2,...]``, ``band:LO-HI`` and ``chirp:LO-HI``.
Every scenario is deterministic by seed: row r of a batch uses seed ``seed + r``; for tones the seed
draws the phases.

Default amplitudes (chosen so that the uncontrolled ``sim1`` tables on the shipped ``fir`` plant have
the paper's shape: sensor RMS of order 0.05-0.15 V and the 52 Hz peak the largest; ``exp3`` puts
its energy in 56 Hz where ``exp2`` spreads it):
"""
from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from plants.errors import BadInput

SIM1_TONES_HZ = (52.0, 55.0, 58.0)
SIM1_AMPS_V = (0.40, 0.12, 0.36)
# The paper's DDPG in Simulation #1 on its identified FIR plant (quoted, not measured): Table 1, RMS
# reduction % per sensor, and Table 2, PSD-peak reduction % per sensor (rows) at SIM1_TONES_HZ (columns).
PAPER_SIM1_RMS_RED_PCT = (57.65, 45.21, 57.36, 49.10)
PAPER_SIM1_PEAK_RED_PCT = ((88.24, 82.13, 63.95), (72.77, 73.18, 62.24), (93.71, 63.97, 74.42), (75.95, 79.64, 64.15))
EXP2_TONES_HZ = (53.0, 56.0, 59.0)
EXP2_AMPS_V = (0.30, 0.14, 0.32)
EXP3_AMPS_V = (0.10, 0.30, 0.08)
NOISE_BAND_HZ = (50.0, 60.0)
NOISE_RMS_V = 0.30          # RMS of the narrow-band training drive (close to sim1's 0.39 V)
DEFAULT_TONE_AMP_V = 0.2    # per tone, for tones: without amplitudes
CHIRP_AMP_V = 0.3
PEAK_BAND_HZ = (50.0, 60.0)  # where noise-like scenarios report PSD peaks

ACCEPTED = "sim1, exp2, exp3, noise, tones:F1,F2,...[@A1,A2,...], band:LO-HI, chirp:LO-HI"


@dataclass(frozen=True)
class Scenario:
    """One exciter signal family. ``tones_hz`` is set for tonal scenarios (PSD peaks at the tones);
    otherwise the peaks are the maxima in ``peak_band_hz``."""

    name: str
    kind: str                      # "tones" | "band" | "chirp"
    tones_hz: tuple = ()
    amps_v: tuple = ()
    band_hz: tuple = NOISE_BAND_HZ
    rms_v: float = NOISE_RMS_V
    peak_band_hz: tuple = PEAK_BAND_HZ

    @property
    def tonal(self) -> bool:
        return self.kind == "tones"

    def drive(self, n_samples: int, fs_hz: float = 1000.0, seed: int = 0, batch: int = 1,
              start: int = 0) -> np.ndarray:
        """Exciter drive x0 (batch, n_samples) volts, samples ``start .. start+n_samples-1``."""
        if n_samples < 0:
            raise BadInput(f"number of samples must be >= 0, got {n_samples}")
        out = np.empty((batch, n_samples))
        for r in range(batch):
            out[r] = self._one(n_samples, fs_hz, seed + r, start)
        return out

    def _one(self, n: int, fs: float, seed: int, start: int) -> np.ndarray:
        rng = np.random.default_rng([seed, 0xAFC])
        t = (start + np.arange(n)) / fs
        if self.kind == "tones":
            phases = rng.uniform(0, 2 * np.pi, len(self.tones_hz))
            return sum(a * np.sin(2 * np.pi * f * t + ph) for f, a, ph in zip(self.tones_hz, self.amps_v, phases))
        if self.kind == "chirp":
            from scipy.signal import chirp

            total = max(n + start, 2)
            t_end = (total - 1) / fs
            return CHIRP_AMP_V * chirp(t, f0=self.band_hz[0], t1=t_end, f1=self.band_hz[1], method="linear")
        # band-limited Gaussian noise: white noise through a 4th-order Butterworth band-pass,
        # with a burn-in so the filter has forgotten its zero start, scaled to rms_v
        from scipy.signal import butter, sosfilt

        lo, hi = self.band_hz
        sos = butter(4, [lo, hi], btype="bandpass", fs=fs, output="sos")
        burn = int(2 * fs)
        white = rng.standard_normal(burn + start + n)
        x = sosfilt(sos, white)[burn:]
        gain = self.rms_v / _band_rms(sos, fs)
        return gain * x[start:start + n]


def _band_rms(sos, fs: float) -> float:
    """RMS of the band-pass output for unit white noise (from the filter's power gain)."""
    from scipy.signal import sosfreqz

    w, h = sosfreqz(sos, worN=8192, fs=fs)
    return float(np.sqrt(np.mean(np.abs(h) ** 2)))


def _floats(text: str, what: str, spec: str) -> tuple:
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise BadInput(f"scenario {spec!r}: {what} must be comma-separated numbers, got {text!r}") from None
    if not all(np.isfinite(vals)):
        raise BadInput(f"scenario {spec!r}: {what} must be finite")
    return vals


def make_scenario(spec: str, fs_hz: float = 1000.0) -> Scenario:
    """Parse a scenario name; malformed specs raise ``BadInput`` saying what is accepted."""
    spec = str(spec).strip()
    nyq = fs_hz / 2
    if spec == "sim1":
        return Scenario("sim1", "tones", SIM1_TONES_HZ, SIM1_AMPS_V)
    if spec == "exp2":
        return Scenario("exp2", "tones", EXP2_TONES_HZ, EXP2_AMPS_V)
    if spec == "exp3":
        return Scenario("exp3", "tones", EXP2_TONES_HZ, EXP3_AMPS_V)
    if spec == "noise":
        return Scenario("noise", "band", band_hz=NOISE_BAND_HZ, rms_v=NOISE_RMS_V)
    if spec.startswith("tones:"):
        body = spec[len("tones:"):]
        freq_text, _, amp_text = body.partition("@")
        freqs = _floats(freq_text, "frequencies", spec)
        for f in freqs:
            if not 0 < f < nyq:
                raise BadInput(f"scenario {spec!r}: frequency {f:g} Hz must lie in (0, {nyq:g}) Hz")
        if amp_text:
            amps = _floats(amp_text, "amplitudes", spec)
            if len(amps) != len(freqs):
                raise BadInput(f"scenario {spec!r}: {len(freqs)} frequencies but {len(amps)} amplitudes")
            if any(a < 0 for a in amps):
                raise BadInput(f"scenario {spec!r}: amplitudes must be >= 0 V")
        else:
            amps = (DEFAULT_TONE_AMP_V,) * len(freqs)
        return Scenario(spec, "tones", freqs, amps)
    m = re.fullmatch(r"(band|chirp):([^-]+)-(.+)", spec)
    if m:
        kind, lo_t, hi_t = m.groups()
        lo, hi = _floats(lo_t, "band edge", spec) + _floats(hi_t, "band edge", spec)
        if not 0 < lo < hi < nyq:
            raise BadInput(f"scenario {spec!r}: need 0 < LO < HI < {nyq:g} Hz")
        peak = (max(lo, PEAK_BAND_HZ[0]), min(hi, PEAK_BAND_HZ[1])) if lo < PEAK_BAND_HZ[1] and hi > PEAK_BAND_HZ[0] else (lo, hi)
        return Scenario(spec, kind, band_hz=(lo, hi), peak_band_hz=peak)
    raise BadInput(f"unknown scenario {spec!r}; accepted: {ACCEPTED}")
