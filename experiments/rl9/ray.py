"""The small-signal loop along the ray from zero to an actor: the loop on fir (linear_loop_matrix) of
alpha x J, J the actor's Jacobian at obs = 0 (4 x 200), for alpha in 0.05 .. 1; radius and frequency
of the largest pole, and |J| (Frobenius, V/V summed over the 200 inputs).

    .venv/bin/python experiments/rl9/ray.py agents/policies/ddpg.pt runs/rl9/F.pt
"""
import sys

import numpy as np
import torch

from agents import rl_common as C
from agents.mlp import load_actor
from plants.registry import design_model_weights

w = design_model_weights("fir")
for path in sys.argv[1:]:
    actor, _ = load_actor(path)
    jac = torch.autograd.functional.jacobian(actor, torch.zeros(200)).double().numpy()
    row = []
    for alpha in (0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0):
        ev = np.linalg.eigvals(C.linear_loop_matrix(alpha * jac, w))
        i = int(np.argmax(np.abs(ev)))
        row.append(f"{alpha:g}: {abs(ev[i]):.4f} @ {abs(np.angle(ev[i])) * 1000 / (2 * np.pi):.0f} Hz")
    print(f"{path}: |J| {np.linalg.norm(jac):.3f}")
    print("   " + "; ".join(row))
