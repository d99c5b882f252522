"""Golden trajectories: a stored short response of each plant kind to a fixed drive, so that a change
in physics is a visible, deliberate test update (tests/test_plants.py compares against them).

Regenerate (only when the physics is meant to change) with:

    python -m plants.golden
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from plants.fileio import atomic_save_npz

GOLDEN_DIR = Path(__file__).resolve().parent / "golden"
PLANTS = ("fir", "ode", "rig", "perturbed:medium:3")
N_SAMPLES = 400


def golden_drive(n: int = N_SAMPLES) -> np.ndarray:
    """(1, n, 5) V: a 55 Hz exciter sine plus a step and a chirp on the actuators."""
    t = np.arange(n) / 1000.0
    d = np.zeros((1, n, 5))
    d[0, :, 0] = 0.5 * np.sin(2 * np.pi * 55 * t)
    d[0, 50:, 1] = 0.3
    d[0, :, 2] = 0.2 * np.sin(2 * np.pi * (20 + 100 * t) * t)
    d[0, 100:200, 3] = -0.4
    d[0, ::7, 4] = 0.25
    return d


def golden_file(name: str) -> Path:
    return GOLDEN_DIR / (name.replace(":", "_") + ".npz")


def response(name: str) -> np.ndarray:
    """The plant's sensors (n, 4) V for ``golden_drive()``, stepped sample by sample, seed 0."""
    from plants.registry import make_plant

    plant = make_plant(name, batch_size=1, seed=0)
    drive = golden_drive()
    return np.stack([plant.step(drive[:, k]) for k in range(drive.shape[1])], axis=1)[0]


def main() -> None:
    for name in PLANTS:
        atomic_save_npz(golden_file(name), sensors=response(name), note=np.str_("made by `python -m plants.golden`"))
        print("wrote", golden_file(name))


if __name__ == "__main__":
    main()
