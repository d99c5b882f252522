"""LQG designs on MODEL: compensator spectral radius (a design-time robustness rule: a stable
compensator), nominal score on MODEL's own plant and the emulated rig (sim1, 10 s after 3 s)."""
import sys, json, itertools, time
import numpy as np
from agents.lqr import LQG
from agents.base import DesignContext
from agents.linear_models import design_weights
from bench.evaluate import evaluate
model = sys.argv[1]
ew = [float(v) for v in sys.argv[2].split(",")]
sn = [float(v) for v in sys.argv[3].split(",")]
only_stable = len(sys.argv) > 4
for e, s in itertools.product(ew, sn):
    t0 = time.time()
    opts = {"effort_weight": e, "sensor_noise_v": s}
    c = LQG(DesignContext(model=model, options=opts))
    rho = float(np.abs(np.linalg.eigvals(c.frozen_state_space()[0])).max())
    row = {"opts": opts, "comp_radius": round(rho, 4)}
    if rho < 1 or not only_stable:
        for plant in (model, "rig"):
            r = evaluate("lqg", plant=plant, scenario="sim1", seconds=10, warmup=3, options=opts, model=model).results[0]
            row[plant] = ([round(v, 1) for v in r["rms"]["reduction_pct"]],
                          round(min(p["reduction_pct"] for p in r["psd_peaks"]), 1), r["stable"])
    row["s"] = round(time.time() - t0, 1)
    print(json.dumps(row), flush=True)
