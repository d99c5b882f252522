"""The old ActorController step (the module forward, agents/mlp.py at 0a4dd92) against the new one
(agents.mlp.FrozenForward) on four ci-sized cells (10 s after 2 s), interleaved, CPU seconds, medians of 3;
and whether the scores are the same. Run: .venv/bin/python experiments/perf26/actor_cells.py"""
import time, numpy as np, torch, statistics as st
torch.set_num_threads(1)
from agents.mlp import DRIVE_LIMIT_V, ActorController, load_actor
from bench.evaluate import evaluate

class OldController(ActorController):
    def step(self, sensors_v, reference_v=None):       # agents/mlp.py at 0a4dd92 (less its shape check)
        sensors_v = np.asarray(sensors_v, dtype=np.float64)
        self._hist[:, 1:] = self._hist[:, :-1]
        self._hist[:, 0] = sensors_v
        with torch.no_grad():
            act = self.actor(torch.from_numpy(self.observation()))
        self._last_u = np.clip(act.numpy().astype(np.float64), -DRIVE_LIMIT_V, DRIVE_LIMIT_V)
        return act.numpy().astype(np.float64)

cells = [("ddpg", "fir", "sim1"), ("sac", "rig", "exp2"), ("ppo", "perturbed:hard:0", "noise"), ("reinforce-bb", "ode", "sim1")]
res = {"old": {}, "new": {}}
for rep in range(3):
    for name, plant, scen in cells:
        actor, _ = load_actor(f"agents/policies/{name}.pt")
        for kind, cls in (("old", OldController), ("new", ActorController)) if rep % 2 == 0 else (("new", ActorController), ("old", OldController)):
            c0 = time.process_time()
            ev = evaluate(cls(actor, name), plant=plant, scenario=scen, seconds=10, warmup=2, seed=0)
            res[kind].setdefault((name, plant), []).append((time.process_time() - c0, ev.results[0]["rms"]["reduction_pct"]))
for key in res["new"]:
    o, n = res["old"][key], res["new"][key]
    same = all(a[1] == b[1] for a, b in zip(o, n))
    print(key, "old %.2f s, new %.2f s (medians of 3, CPU), same scores: %s" % (st.median(x[0] for x in o), st.median(x[0] for x in n), same))
