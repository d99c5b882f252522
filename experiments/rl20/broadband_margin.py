"""Does the rig's open-loop broadband record flag, before any closed-loop test, the actors that fail
on the rig? (policies README, "What to try next": a robust-stability check from identification data.)

The `fir` model is identified from 50-60 Hz records only (``plants.identify``), so its error out of the
band is unknown to it. ``plants/data/rig_broadband.npz`` is an open-loop record of the rig emulator
with all five inputs driven by independent 5-200 Hz noise (0.15 V rms each, 20 s): the kind of
measurement one makes before any controller runs. From it:

- ``G_bb(f)`` (4, 4): the actuator-to-sensor frequency response by the multi-input H1 estimator,
  ``S_yu S_uu^-1`` from ``scipy.signal.csd`` (Welch, ``NPERSEG`` samples), on 5-200 Hz;
- the plant ``fir-broadband``: the 600-tap ridge FIR identified from the same record.

Per actor, K(f) is its obs = 0 Jacobian (4, 200) as a 50-lag filter on the sensors, and S = (I - G K)^-1
the model's sensitivity. Printed:

- the loop's pole radius on `fir` (the training model) and on ``fir-broadband`` (``linear_loop_radius``);
- the small-gain margin: max over 5-200 Hz of the largest singular value of E K S, with the
  model's error E = G_bb - G_fir. Below 1 the loop is stable for every plant within |E(f)| of the
  model (sufficient, not necessary); and its largest eigenvalue modulus at that frequency.

Session 20 measured the margin at 20-300 for every actor: the error of `fir` out of the band (2-3.5 V/V
at 30-80 Hz, where the rig's gain is 0.2-0.5 V/V) is larger than the plant, so no bound from it can
certify a loop. The radius on ``fir-broadband`` is the informative column.

    .venv/bin/python experiments/rl20/broadband_margin.py ACTOR [ACTOR ...]
"""
import sys
from pathlib import Path

import numpy as np
import torch
from scipy import signal

from agents.mlp import load_actor
from agents.rl_common import OBS_DIM, linear_loop_radius
from plants.measurements import load_measurement
from plants.registry import design_model_weights

FS = 1000.0
NPERSEG = 1000          # 1 Hz bins, 39 Welch averages (50 % overlap) over the 20-s record
BAND_HZ = (5.0, 200.0)  # where the record excites the rig
RECORD = Path(__file__).resolve().parents[2] / "plants" / "data" / "rig_broadband.npz"


def h1_response(u: np.ndarray, y: np.ndarray):
    """Multi-input H1 estimate from u (T, m) V and y (T, p) V: (f (F,), G (F, p, m) V/V)."""
    m, p = u.shape[1], y.shape[1]
    f, _ = signal.csd(u[:, 0], u[:, 0], fs=FS, nperseg=NPERSEG)
    suu = np.empty((len(f), m, m), complex)
    syu = np.empty((len(f), p, m), complex)
    for i in range(m):
        for j in range(m):
            # scipy's csd(x, y) is E[conj(X) Y]: S_{u_j u_i} element (i, j) of E[u u^H] needs csd(u_j, u_i)
            suu[:, i, j] = signal.csd(u[:, j], u[:, i], fs=FS, nperseg=NPERSEG)[1]
        for o in range(p):
            syu[:, o, i] = signal.csd(u[:, i], y[:, o], fs=FS, nperseg=NPERSEG)[1]
    return f, syu @ np.linalg.inv(suu)


def fir_response(w: np.ndarray, f: np.ndarray) -> np.ndarray:
    """(F, 4, 5) response of FIR taps w (4, 5, L)."""
    z = np.exp(-2j * np.pi * np.outer(f, np.arange(w.shape[-1])) / FS)
    return np.einsum("oik,fk->foi", w, z)


def main(actors: list) -> None:
    rec = load_measurement(RECORD)
    f, g_all = h1_response(rec.inputs, rec.outputs)          # inputs x0..x4
    band = (f >= BAND_HZ[0]) & (f <= BAND_HZ[1])
    f, g_bb = f[band], g_all[band][:, :, 1:]
    w_fir = design_model_weights("fir")
    g_fir = fir_response(w_fir, f)[:, :, 1:]
    w_bb = design_model_weights("fir-broadband")
    g_fbb = fir_response(w_bb, f)[:, :, 1:]
    err = g_bb - g_fir
    sv_e = np.linalg.svd(err, compute_uv=False)[:, 0]
    sv_g = np.linalg.svd(g_bb, compute_uv=False)[:, 0]
    print(f"fir-broadband against the H1 estimate: max |G_bb - G_fir-broadband| "
          f"{np.linalg.svd(g_bb - g_fbb, compute_uv=False)[:, 0].max():.3f}")
    for lo, hi in ((5, 40), (40, 50), (50, 60), (60, 80), (80, 100), (100, 200)):
        s = (f >= lo) & (f < hi)
        i = np.argmax(np.where(s, sv_e, 0))
        print(f"  model error |G_bb - G_fir| {lo}-{hi} Hz: max {sv_e[i]:.3f} at {f[i]:.0f} Hz (|G_bb| there {sv_g[i]:.3f})")
    zk = np.exp(-2j * np.pi * np.outer(f, np.arange(1, 51)) / FS)
    eye = np.eye(4)
    print("actor\tradius fir (Hz)\tradius fir-broadband (Hz)\tmax sv(E K S) (Hz)\trho(E K S) there")
    for name in actors:
        actor, _ = load_actor(name)
        actor.eval()
        jac = torch.autograd.functional.jacobian(lambda o: actor(o), torch.zeros(OBS_DIM)).double().numpy()
        kf = np.einsum("alj,fl->faj", jac.reshape(4, 50, 4), zk)
        s = np.linalg.inv(eye - g_fir @ kf)
        eks = err @ kf @ s
        sv = np.linalg.svd(eks, compute_uv=False)[:, 0]
        i = int(np.argmax(sv))
        rho = np.abs(np.linalg.eigvals(eks[i])).max()
        r0 = linear_loop_radius(actor, weights=w_fir)
        r1 = linear_loop_radius(actor, weights=w_bb)
        print(f"{name}\t{r0['radius']:.4f} ({r0['frequency_hz']:.1f})\t{r1['radius']:.4f} ({r1['frequency_hz']:.1f})"
              f"\t{sv[i]:.3f} ({f[i]:.0f})\t{rho:.3f}", flush=True)


if __name__ == "__main__":
    if len(sys.argv) < 2:
        raise SystemExit(__doc__)
    main(sys.argv[1:])
