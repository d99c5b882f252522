"""Plant names (``--plant``) -> plant objects.

- ``fir``: the FIR plant identified from the shipped rig records; ``fir:PATH`` a plant file.
- ``fir-broadband``: a 600-tap FIR identified from the rig's open-loop broadband record
  (``plants/data/rig_broadband.npz``, all five inputs 5-200 Hz): a second identified model, exact out
  of the 50-60 Hz band where ``fir`` is not (``plants/data/fir_broadband.npz``).
- ``ode``: the 3-DOF model; ``ode-corrected``: the same after the residual loop added what it lacked.
- ``rig``: the rig emulator (results on it are emulated experiments).
- ``perturbed:TIER:SEED``: one member of the perturbation family (all batch rows the same member);
  ``perturbed:TIER``: batch row r is member ``seed + r`` (domain randomisation).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from plants.base import Plant
from plants.errors import BadInput

ACCEPTED = "fir, fir:PATH, fir-broadband, ode, ode-corrected, rig, perturbed:TIER:SEED, perturbed:TIER (TIER: easy, medium, hard)"
ODE_CORRECTED_FILE = Path(__file__).resolve().parent / "data" / "ode_corrected.npz"
BROADBAND_FILE = Path(__file__).resolve().parent / "data" / "fir_broadband.npz"
BROADBAND_TAPS = 600


def parse_plant_name(name: str) -> tuple[str, dict]:
    """Split a plant name into (kind, arguments); unknown or malformed names raise ``BadInput``."""
    from plants.perturb import TIERS

    name = str(name).strip()
    if name in ("fir", "ode", "ode-corrected", "rig"):
        return name, {}
    if name == "fir-broadband":
        return "fir", {"path": str(BROADBAND_FILE)}
    if name.startswith("fir:"):
        path = name[4:]
        if not path:
            raise BadInput(f"plant {name!r}: fir:PATH needs a plant file path")
        return "fir", {"path": path}
    if name.startswith("perturbed:"):
        parts = name.split(":")
        if len(parts) not in (2, 3) or parts[1] not in TIERS:
            raise BadInput(f"plant {name!r}: expected perturbed:TIER[:SEED] with TIER in {', '.join(TIERS)}")
        if len(parts) == 3:
            try:
                seed = int(parts[2])
            except ValueError:
                raise BadInput(f"plant {name!r}: SEED must be an integer, got {parts[2]!r}") from None
            if seed < 0:
                raise BadInput(f"plant {name!r}: SEED must be >= 0")
            return "perturbed", {"tier": parts[1], "seed": seed}
        return "perturbed", {"tier": parts[1], "seed": None}
    raise BadInput(f"unknown plant {name!r}; accepted: {ACCEPTED}")


def make_plant(name: str, batch_size: int = 1, seed: int = 0, dtype=np.float64) -> Plant:
    """Build the plant ``name`` for ``batch_size`` rows. ``seed`` seeds sensor noise (rig) and the
    members of ``perturbed:TIER`` (row r is member seed + r)."""
    kind, args = parse_plant_name(name)
    if kind == "fir":
        from plants.fir import load_fir_plant

        return load_fir_plant(args.get("path"), batch_size=batch_size, dtype=dtype, name=name)
    if kind == "ode":
        from plants.ode import make_ode_plant

        return make_ode_plant(batch_size=batch_size, dtype=dtype)
    if kind == "ode-corrected":
        from plants.ode_corrected import make_ode_corrected_plant

        return make_ode_corrected_plant(batch_size=batch_size, dtype=dtype)
    if kind == "rig":
        from plants.rig import RigPlant

        return RigPlant(batch_size=batch_size, dtype=dtype, seed=seed)
    if kind == "perturbed":
        from plants.fir import FIRPlant, load_fir_plant
        from plants.perturb import perturb_weights, perturbed_batch

        nominal = load_fir_plant().weights
        if args["seed"] is not None:
            w = perturb_weights(nominal, args["tier"], args["seed"])
            return FIRPlant(w, batch_size=batch_size, dtype=dtype, name=name)
        w = perturbed_batch(nominal, args["tier"], range(seed, seed + batch_size))
        return FIRPlant(w, dtype=dtype, name=name)
    raise AssertionError(kind)


def design_model_weights(name: str = "fir", taps: int = 50) -> np.ndarray:
    """FIR taps (4, 5, N) of a design model given to model-based controllers (default: ``fir``).

    FIR plants give their own taps; other linear plants (``ode``, ``ode-corrected``) give their
    impulse responses truncated to ``taps`` samples (what an FIR-based design can be handed of them).
    The rig is not a model: it is refused."""
    plant = make_plant(name)
    if hasattr(plant, "weights"):
        if plant.weights.ndim != 3:
            raise BadInput(f"design model {name!r} is a family of plants, not one model")
        return plant.weights
    if not plant.linear:
        raise BadInput(f"design model {name!r} is not a linear model (the rig is the hardware stand-in)")
    plant = make_plant(name, batch_size=5)
    impulse = np.zeros((5, taps, 5))
    impulse[np.arange(5), 0, np.arange(5)] = 1.0
    y = plant.simulate(impulse)            # (5 inputs, taps, 4 outputs)
    return np.transpose(y, (2, 0, 1)).copy()  # (4, 5, taps)
