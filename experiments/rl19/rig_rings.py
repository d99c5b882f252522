"""Where an actor's loop puts the vibration on a plant: Welch PSD power of the controlled sensors by band.

Runs ``bench.evaluate.evaluate(ACTOR, plant=PLANT, scenario="sim1", seconds=30, warmup=5)`` (seed 0) and
sums the Welch PSD (4,096-sample segments, fs 1 kHz) of the four controlled sensors over 0-50, 50-60,
60-70, 70-150 and 150-500 Hz (V^2), with the uncontrolled run's for reference, and the frequency of the
largest controlled PSD value outside 50-60 Hz. Session 19 used it on the rig emulator to find where the
loops that amplify it ring (policies README, "Where the drive noise's robustness lies").

    .venv/bin/python experiments/rl19/rig_rings.py PLANT ACTOR [ACTOR ...]
"""
import sys

import numpy as np
from scipy.signal import welch

from bench.evaluate import evaluate

BANDS_HZ = ((0, 50), (50, 60), (60, 70), (70, 150), (150, 500))


def band_powers(sensors: np.ndarray, fs_hz: float = 1000.0):
    """sensors (T, 4) V -> (frequencies (F,), summed PSD (F,) V^2/Hz, {band: power V^2})."""
    f, p = welch(sensors, fs=fs_hz, nperseg=4096, axis=0)
    tot, df = p.sum(1), f[1] - f[0]
    return f, tot, {b: float(tot[(f >= b[0]) & (f < b[1])].sum() * df) for b in BANDS_HZ}


def main(plant: str, actors: list) -> None:
    for actor in actors:
        ev = evaluate(actor, plant=plant, scenario="sim1", seconds=30, warmup=5)
        n = ev.warmup_samples
        _, _, unc = band_powers(ev.uncontrolled.sensors[0, n:])
        f, tot, ctl = band_powers(ev.controlled.sensors[0, n:])
        off = (f < 50) | (f >= 60)
        peak = f[np.argmax(np.where(off, tot, 0))]
        print(f"{actor} on {plant}: " + "; ".join(f"{lo}-{hi} Hz {ctl[(lo, hi)]:.2e} (unc {unc[(lo, hi)]:.1e})"
                                                  for lo, hi in BANDS_HZ) + f"; largest outside 50-60 Hz at {peak:.1f} Hz",
              flush=True)


if __name__ == "__main__":
    if len(sys.argv) < 3:
        raise SystemExit(__doc__)
    main(sys.argv[1], sys.argv[2:])
