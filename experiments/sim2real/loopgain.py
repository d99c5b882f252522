"""Loop gain of the fir-designed LQG with the fir model and with the rig (linear, from its impulse response)."""
import sys, json
import numpy as np
from plants.registry import make_plant
from agents.linear_models import design_weights
from agents.lqr import LQG
from agents.base import DesignContext
opts = json.loads(sys.argv[1]) if len(sys.argv) > 1 else {}
w = design_weights("fir")
rig = make_plant("rig", batch_size=5, seed=0)
T = 3000
def run(drives):
    rig.reset(); rig.manual_seed(0)
    return np.stack([rig.step(drives[:, t]) for t in range(T)], 1)
d = np.zeros((5, T, 5))
for i in range(5): d[i, 0, i] = 0.5
h = (run(d) - run(np.zeros_like(d))) / 0.5        # (input, t, sensor)
ctrl = LQG(DesignContext(options=opts))
a, b, c, dd = ctrl.frozen_state_space()           # input y(n-1), output u(n)
nx = a.shape[0]
print("controller spectral radius", np.abs(np.linalg.eigvals(a)).max())
for f0 in (20, 34, 40, 45, 50, 55, 60, 65, 70, 74, 80, 91, 137):
    z = np.exp(2j * np.pi * f0 / 1000)
    K = (c @ np.linalg.solve(z * np.eye(nx) - a, b) + dd) / z      # y(n) -> u(n): one sample delay of y
    zz = np.exp(-2j * np.pi * f0 / 1000 * np.arange(T))
    Grig = np.einsum("itj,t->ji", h, zz)[:, 1:]
    Gfir = np.einsum("jit,t->ji", w, zz[:50])[:, 1:]
    lr = np.linalg.eigvals(Grig @ K); lf = np.linalg.eigvals(Gfir @ K)
    print(f"{f0:4d} Hz |K| {np.linalg.norm(K, 2):8.2f}  eig(G_fir K) max {np.abs(lf).max():7.2f}  eig(G_rig K) max {np.abs(lr).max():7.2f}  min|1+eig| rig {np.abs(1+lr).min():.2f} fir {np.abs(1+lf).min():.2f}")
