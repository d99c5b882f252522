"""Clone LQG variants into the actor (lsq-embed) and score clone on fir/sim1 and training members."""
import sys, json, time
import numpy as np, torch
torch.set_num_threads(1)
from agents import rl_common as C
from agents.ddpg import DDPGConfig
for opts in json.loads(sys.argv[1]):
    t0 = time.time()
    cfg = DDPGConfig(plant=sys.argv[2], bc_teacher="lqg", bc_teacher_options=opts, bc_epochs=0, threads=1,
                     bc_rows=int(sys.argv[3]), bc_probe_v=float(sys.argv[4]), bc_dagger_rounds=int(sys.argv[5]))
    actor = C.make_actor(cfg)
    bc = C.behaviour_clone(actor, cfg, log=lambda m: None)
    ev = C.quick_eval(actor, "fir", "sim1", 4.5)
    sel = C.quick_eval(actor, "perturbed:medium", "sim1", 4.5, batch=8)
    sele = C.quick_eval(actor, "perturbed:easy", "sim1", 4.5, batch=8)
    print(json.dumps({"opts": opts, "fir_worst_psd": round(ev["worst_psd_pct"], 1), "fir_rms": np.round(ev["rms_red_pct"], 1).tolist(),
                      "easy_worst_member": [round(sele["worst_member_psd_pct"], 1), round(sele["worst_member_rms_pct"], 1)],
                      "med_worst_member": [round(sel["worst_member_psd_pct"], 1), round(sel["worst_member_rms_pct"], 1)],
                      "wall": round(time.time() - t0)}), flush=True)
