"""Frequency responses of an actor's small-signal loop on fir: controller gain |K| (largest singular
value, V/V) and sensitivity |S| = |(I - G K)^-1|, and the loop radius at obs = 0.

    .venv/bin/python experiments/rl8/loopfreq.py ACTOR.pt [ACTOR.pt ...]
"""
import sys, numpy as np, torch
from agents.mlp import load_actor
from plants.registry import design_model_weights
from agents import rl_common as C
w = design_model_weights("fir"); g = w[:, 1:, :]            # (4,4,L)
fs = 1000.0
for path in sys.argv[1:]:
    actor, _ = load_actor(path)
    jac = torch.autograd.functional.jacobian(actor, torch.zeros(200)).double().numpy()  # (4,200)
    Jk = jac.reshape(4, 50, 4)   # (act, lag, sensor): obs[4k+j] = sensor j at lag k (lag 0 = y(n-1) when applied)
    rad = C.linear_loop_radius(actor, weights=w)
    row = []
    for f in (10, 20, 30, 40, 50, 52, 55, 58, 60, 70, 80, 100, 150):
        z = np.exp(-2j*np.pi*f/fs)
        K = sum(Jk[:, k, :] * z**(k+1) for k in range(50))     # u = K y (one-sample delay: obs at step n is y up to n-1)
        G = sum(g[:, :, k] * z**k for k in range(g.shape[2]))
        L = G @ K
        S = np.linalg.inv(np.eye(4) - L)
        row.append(f"{f}Hz |K|={np.linalg.norm(K,2):.2f} |S|={np.linalg.norm(S,2):.2f}")
    print(path.split('/')[-1], f"radius {rad['radius']:.4f} at {rad['frequency_hz']:.1f} Hz")
    print("   ", "; ".join(row))
