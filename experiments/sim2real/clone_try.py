"""Clone an LQG teacher into the actor (lsq-embed) with given BC settings; score the clone on the
design plant and on the emulated rig (sim1, 10 s after 3 s, quick_eval)."""
import sys, json, time
import torch
from agents.ddpg import DDPGConfig
from agents.rl_common import make_actor, behaviour_clone, quick_eval
torch.set_num_threads(1)
plant = sys.argv[1]
for spec in sys.argv[2:]:
    kw = json.loads(spec)
    t0 = time.time()
    cfg = DDPGConfig(plant=plant, seed=0, bc_teacher="lqg", bc_model=plant, bc_epochs=0, bc_ridge=1e-6, eval_plant=plant)
    for k, v in kw.items():
        setattr(cfg, k, v)
    actor = make_actor(cfg)
    behaviour_clone(actor, cfg, log=lambda m: None)
    row = {"spec": kw}
    for p in (plant, "rig"):
        ev = quick_eval(actor, p, "sim1", seconds=10, warmup_s=3)
        row[p] = ([round(v, 1) for v in ev["rms_red_pct"]], round(ev["worst_psd_pct"], 1))
    row["s"] = round(time.time() - t0)
    print(json.dumps(row), flush=True)
