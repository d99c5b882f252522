"""Scan LQG options on TRAINING members (perturbed seeds 1000+), never the study's 0..31 or the rig."""
import sys, time, json, itertools
import numpy as np, torch
torch.set_num_threads(1)
from bench.evaluate import evaluate
from bench.studies import member_numbers

def enh(name, plant, scen, seed, batch, opts, seconds=6.0, warmup=2.0):
    ev = evaluate(name, plant=plant, scenario=scen, seconds=seconds, warmup=warmup, seed=seed, batch=batch, options=opts)
    m = [member_numbers(r) for r in ev.results]
    return np.mean([x["enhanced"] for x in m]), np.median([x["worst_peak_pct"] if x["stable"] else -1e9 for x in m]), np.median([x["mean_rms_pct"] for x in m])

grid = json.loads(sys.argv[1])
for opts in grid:
    t0 = time.time()
    row = {"opts": opts}
    e = enh("lqg", "fir", "sim1", 0, 1, opts)
    row["fir_sim1"] = (round(e[1], 1), round(e[2], 1))
    for tier in sys.argv[2].split(","):
        for scen in ("sim1", "noise"):
            e = enh("lqg", f"perturbed:{tier}", scen, 1000, 16, opts)
            row[f"{tier}_{scen}"] = (round(e[0], 2), round(e[1], 1), round(e[2], 1))
    row["wall"] = round(time.time() - t0)
    print(json.dumps(row), flush=True)
