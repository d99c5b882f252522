"""Record the rig emulator the way the paper measured its rig, and ship the records.

Each input in turn (x0 exciter, x1..x4 actuators) is driven alone with 50-60 Hz narrow-band random
noise (``IDENT_SECONDS`` s, ``IDENT_RMS_V`` V RMS) while d1..d4 are recorded; one broadband record
(all five inputs at once, independent 5-200 Hz noise) is kept for validation outside the band.
Regenerate (deterministic) with:

    python -m plants.record            # writes plants/data/rig_x0.npz ... rig_x4.npz, rig_broadband.npz

Files follow the contract's measurement format (.npz, one variable per column, scalar ``fs``).
Results on the rig are emulated experiments, not measurements of hardware.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from plants.base import INPUT_NAMES, OUTPUT_NAMES
from plants.fileio import atomic_save_npz
from plants.rig import RigPlant
from plants.scenarios import Scenario

DATA_DIR = Path(__file__).resolve().parent / "data"
IDENT_SECONDS = 30.0
IDENT_RMS_V = 0.3
BROADBAND_SECONDS = 20.0
BROADBAND_RMS_V = 0.15
SEED = 2022
COMMAND = "python -m plants.record"


def record_files() -> list[Path]:
    """The shipped identification records (x0..x4), in input order."""
    return [DATA_DIR / f"rig_{name}.npz" for name in INPUT_NAMES]


def record(drive_v: np.ndarray, seed: int) -> np.ndarray:
    """Run the rig from rest with drives (T, 5) V; return the sensors (T, 4) V."""
    rig = RigPlant(batch_size=1, seed=seed)
    return rig.simulate(drive_v[None])[0]


def _save(path: Path, drive: np.ndarray, sensors: np.ndarray, fs_hz: float, note: str) -> None:
    cols = {name: drive[:, i].astype(np.float32) for i, name in enumerate(INPUT_NAMES)}
    cols.update({name: sensors[:, j].astype(np.float32) for j, name in enumerate(OUTPUT_NAMES)})
    atomic_save_npz(path, fs=np.float64(fs_hz), note=np.str_(note), **cols)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(DATA_DIR), help="folder for the records")
    args = ap.parse_args(argv)
    out = Path(args.out)
    fs = 1000.0
    n = int(IDENT_SECONDS * fs)
    band = Scenario("ident", "band", band_hz=(50.0, 60.0), rms_v=IDENT_RMS_V)
    for i, name in enumerate(INPUT_NAMES):
        drive = np.zeros((n, 5))
        drive[:, i] = band.drive(n, fs, seed=SEED + i)[0]
        sensors = record(drive, seed=SEED + 100 + i)
        _save(out / f"rig_{name}.npz", drive, sensors, fs,
              f"rig emulator, {name} alone, 50-60 Hz noise {IDENT_RMS_V} V rms; made by `{COMMAND}`")
    nb = int(BROADBAND_SECONDS * fs)
    wide = Scenario("broadband", "band", band_hz=(5.0, 200.0), rms_v=BROADBAND_RMS_V)
    drive = np.stack([wide.drive(nb, fs, seed=SEED + 10 + i)[0] for i in range(5)], axis=1)
    sensors = record(drive, seed=SEED + 200)
    _save(out / "rig_broadband.npz", drive, sensors, fs,
          f"rig emulator, all inputs, 5-200 Hz noise {BROADBAND_RMS_V} V rms each; made by `{COMMAND}`")
    print(f"wrote {len(INPUT_NAMES) + 1} records to {out}")


if __name__ == "__main__":
    main()
