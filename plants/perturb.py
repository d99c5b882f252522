"""The FIR perturbation family (plant name ``perturbed:TIER:SEED``): random members around the
nominal identified plant, for robustness studies under plant mismatch.

Each member applies, to every one of the 20 paths independently, a gain error and a phase error
(a constant phase rotation of the path's narrow-band response, via the Hilbert transform of its
impulse response), then to each input an extra transport delay (whole samples), then white tap
noise relative to the path's RMS tap. Spread per tier (uniform draws):

| tier   | gain      | phase     | extra delay (samples) | tap noise |
|--------|-----------|-----------|-----------------------|-----------|
| easy   | +-10 %    | +-10 deg  | 0                     | 2 %       |
| medium | +-30 %    | +-30 deg  | 0..1                  | 5 %       |
| hard   | +-60 %    | +-60 deg  | 0..3                  | 10 %      |

Members are reproducible by (tier, seed).
"""
from __future__ import annotations

import numpy as np

from plants.errors import BadInput

TIERS = {
    "easy": {"gain": 0.10, "phase_deg": 10.0, "max_delay": 0, "tap_noise": 0.02},
    "medium": {"gain": 0.30, "phase_deg": 30.0, "max_delay": 1, "tap_noise": 0.05},
    "hard": {"gain": 0.60, "phase_deg": 60.0, "max_delay": 3, "tap_noise": 0.10},
}


def _hilbert_taps(w: np.ndarray) -> np.ndarray:
    """Discrete Hilbert transform of each impulse response along the last axis (zero-padded 4x)."""
    from scipy.signal import hilbert

    n = w.shape[-1]
    pad = np.zeros(w.shape[:-1] + (4 * n,))
    pad[..., :n] = w
    return np.imag(hilbert(pad, axis=-1))[..., :n]


def perturb_weights(weights: np.ndarray, tier: str, seed: int) -> np.ndarray:
    """One perturbed member: (4, 5, N) nominal taps -> (4, 5, N) perturbed taps."""
    if tier not in TIERS:
        raise BadInput(f"unknown perturbation tier {tier!r}; accepted: {', '.join(TIERS)}")
    spec = TIERS[tier]
    w = np.asarray(weights, dtype=np.float64)
    n_out, n_in, n = w.shape
    rng = np.random.default_rng([int(seed), 0x9E27, list(TIERS).index(tier)])
    gain = 1 + rng.uniform(-spec["gain"], spec["gain"], (n_out, n_in, 1))
    phase = np.deg2rad(rng.uniform(-spec["phase_deg"], spec["phase_deg"], (n_out, n_in, 1)))
    delay = rng.integers(0, spec["max_delay"] + 1, n_in)
    out = gain * (np.cos(phase) * w - np.sin(phase) * _hilbert_taps(w))
    for i, d in enumerate(delay):
        if d:
            out[:, i, d:] = out[:, i, :-d].copy()
            out[:, i, :d] = 0
    rms = np.sqrt(np.mean(w**2, axis=-1, keepdims=True))
    out += spec["tap_noise"] * rms * rng.standard_normal(out.shape)
    return out


def perturbed_batch(weights: np.ndarray, tier: str, seeds) -> np.ndarray:
    """(B, 4, 5, N): one member per seed."""
    return np.stack([perturb_weights(weights, tier, int(s)) for s in seeds])
