"""Held-out robustness of actor files: members 0..31 (the robustness suite's; training used random
member seeds from the env rng and selection members 1000+), 10 s after 2 s; fir/sim1 and rig/sim1 30 s after 5 s."""
import sys, json, time
import numpy as np, torch
torch.set_num_threads(1)
from bench.evaluate import evaluate
from bench.studies import member_numbers, summarise
out = {}
for name in sys.argv[1].split(","):
    t0 = time.time()
    row = {}
    for plant in ("fir", "rig"):
        ev = evaluate(name, plant=plant, scenario="sim1", seconds=30, warmup=5)
        r = ev.results[0]
        row[f"{plant}/sim1"] = {"rms_pct": [round(v, 2) for v in r["rms"]["reduction_pct"]],
                                "psd_pct": [round(p["reduction_pct"], 2) for p in r["psd_peaks"]], "stable": r["stable"]}
    for tier in sys.argv[2].split(","):
        for scen in ("sim1", "exp2", "noise"):
            ev = evaluate(name, plant=f"perturbed:{tier}", scenario=scen, seconds=10, warmup=2, seed=0, batch=32)
            s = summarise([member_numbers(r) for r in ev.results])
            row[f"{tier}/{scen}"] = {k: (round(v, 3) if isinstance(v, float) else v) for k, v in s.items()}
    row["wall_s"] = round(time.time() - t0)
    out[name] = row
    print(json.dumps({name: row}), flush=True)
