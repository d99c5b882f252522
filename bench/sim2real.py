"""Simulation versus (emulated) experiment: the same frozen controller, the same exciter drive, once
on a model plant (e.g. ``fir``) and once on the ``rig`` emulator; the NMSE between the two runs'
sensor signals and actuator signals (the paper's Exp #1 comparison: 14-19 % and 11-17 %, quoted)."""
from __future__ import annotations

import numpy as np

from bench import metrics
from bench.evaluate import evaluate

PAPER_NMSE_PCT = {"sensors": [14, 17, 15, 19], "actuators": [17, 11, 13, 15]}  # quoted, Exp #1


def sim_vs_experiment(controller: str, sim_plant: str = "fir", scenario: str = "sim1", seconds: float = 30.0,
                      warmup: float = 5.0, seed: int = 0, model: str = "fir") -> dict:
    """NMSE (fractions) per sensor and per actuator between the controlled runs on ``sim_plant`` and
    on ``rig``, over the scored window, plus both evaluation results."""
    sim = evaluate(controller, plant=sim_plant, scenario=scenario, seconds=seconds, warmup=warmup, seed=seed, model=model)
    exp = evaluate(controller, plant="rig", scenario=scenario, seconds=seconds, warmup=warmup, seed=seed, model=model)
    k = sim.warmup_samples
    ys, ye = sim.controlled.sensors[0, k:], exp.controlled.sensors[0, k:]
    us, ue = sim.controlled.drives[0, k:], exp.controlled.drives[0, k:]
    act = metrics.nmse(ue, us) if np.any(ue) else np.full(4, np.nan)
    return {"controller": controller, "sim_plant": sim_plant, "scenario": scenario, "seed": seed,
            "sensor_nmse": [float(v) for v in metrics.nmse(ye, ys)],
            "actuator_nmse": [None if not np.isfinite(v) else float(v) for v in act],
            "simulation": sim.results[0], "experiment": exp.results[0]}
