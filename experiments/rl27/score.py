import json, subprocess, sys
from agents import rl_common as C
from agents.mlp import load_actor, actor_hash
for name in sys.argv[1:]:
    res = {}
    for plant in ("fir", "rig"):
        out = subprocess.run([".venv/bin/avcbench", "evaluate", name, "--plant", plant, "--scenario", "sim1", "--json"],
                             capture_output=True, text=True, check=True).stdout
        res[plant] = json.loads(out)
    f = res["fir"]
    rms = [round(x, 1) for x in f["rms"]["reduction_pct"]]
    peaks = f["psd_peaks"]
    worst = min(p["reduction_pct"] for p in peaks)
    cells = sum(p["reduction_pct"] >= C.PAPER_SIM1_PEAK_RED_PCT[p["sensor"] - 1][i % 3] for i, p in enumerate(peaks))
    r = res["rig"]
    meta = load_actor(name)[1]["provenance"]
    print(name, meta.get("selected"), "| fir RMS", rms, "worst peak %.1f" % worst, "Table 2 cells", cells,
          "| rig RMS %.1f-%.1f, worst peak %.1f" % (min(r["rms"]["reduction_pct"]), max(r["rms"]["reduction_pct"]),
                                                   min(p["reduction_pct"] for p in r["psd_peaks"])), "| hash", actor_hash(load_actor(name)[0]))
