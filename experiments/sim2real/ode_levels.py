"""The ode-designed LQG at the rig's signal-to-noise ratio: does it then fail on the rig (the paper's
Section 5)? Our 3-DOF model's sensors read 0.3-7 mV under the 50-60 Hz exciter (rig: 70-100 mV), so the
default design (sensor noise 1 mV) barely uses them. Scaling the assumed sensor noise down by the level
ratio gives the design the rig's SNR; a smaller effort weight lets it cancel its own model's response
(the paper's reward has no effort term). Arguments: sensor noises (V), effort weights (V^2/V^2). Emulated experiments on the rig, 30 s after 5 s."""
import json, sys
import numpy as np
from bench.evaluate import evaluate
import itertools
for sn, ew in itertools.product([float(v) for v in sys.argv[1].split(",")], [float(v) for v in sys.argv[2].split(",")]):
    opts = {"sensor_noise_v": sn, "effort_weight": ew}
    row = dict(opts)
    for plant, scen in (("ode", "tones:55"), ("rig", "tones:55"), ("ode", "sim1"), ("rig", "sim1")):
        ev = evaluate("lqg", plant=plant, scenario=scen, seconds=30, warmup=5, model="ode", options=opts)
        r = ev.results[0]
        row[f"{plant}/{scen}"] = ([round(v, 1) for v in r["rms"]["reduction_pct"]],
                                  round(min(p["reduction_pct"] for p in r["psd_peaks"]), 1), r["stable"],
                                  round(float(np.sqrt((ev.controlled.drives[0] ** 2).mean())), 4))
    print(json.dumps(row), flush=True)
