"""Does the identification method explain how far `fir` is from the rig out of band? (issue 8)

The largest actuator-to-sensor gain (max over the 16 paths) of the FIR models identified from the
shipped 50-60 Hz records by each method, against the rig emulator's (its linear impulse response,
3 s, from 0.5 V impulses with noise and hardening in place; diagnosis only).

    .venv/bin/python experiments/sim2real/ident_oob.py      # ~1 min
"""
import numpy as np

from plants.identify import identify_shipped
from plants.registry import make_plant

T = 3000
FREQS_HZ = (5, 10, 20, 34, 40, 45, 48, 50, 52, 55, 58, 60, 62, 65, 74, 91, 137, 250, 499)

rig = make_plant("rig", batch_size=5, seed=0)


def run(drives):
    rig.reset()
    rig.manual_seed(0)
    return np.stack([rig.step(drives[:, t]) for t in range(T)], 1)


d = np.zeros((5, T, 5))
for i in range(5):
    d[i, 0, i] = 0.5
h = (run(d) - run(np.zeros_like(d))) / 0.5                                   # (input, t, sensor)
fs = np.arange(1, 500)
zz = np.exp(-2j * np.pi * fs[:, None] / 1000 * np.arange(T)[None])
gains = {"rig": np.abs(np.einsum("itj,ft->fji", h, zz)[:, :, 1:]).max((1, 2))}
worst = {}
for method in ("lms", "nlms", "ridge"):
    ident = identify_shipped(method)
    worst[method] = float(np.nanmax(ident.nmse))
    gains[method] = np.abs(np.einsum("jit,ft->fji", ident.weights, zz[:, :50])[:, :, 1:]).max((1, 2))
print("worst held-out path NMSE:", {m: round(v, 3) for m, v in worst.items()})
print("Hz    " + "  ".join(f"{k:>6}" for k in gains))
for f0 in FREQS_HZ:
    print(f"{f0:4d}  " + "  ".join(f"{g[f0 - 1]:6.3f}" for g in gains.values()))
out = (fs < 45) | (fs > 65)
print("max outside 45-65 Hz:", {k: round(float(g[out].max()), 3) for k, g in gains.items()})
