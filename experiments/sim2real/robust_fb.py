"""How much can a feedback controller designed on `fir` alone do on the rig, if it is made robust
to what the identification records cannot tell? (issue 8; a diagnosis, not a shipped controller)

The controller has the RL actor's own linear structure, u(n) = sum_{k=1..50} K_k y(n-k) (K_k 4 x 4
V/V), and is designed in the frequency domain on the `fir` model only (2,000 points, 0-500 Hz):

    minimise  mean_s E_s(controlled) / E_s(uncontrolled)            (50-60 Hz exciter band, per sensor s)
            + rho * drive energy / uncontrolled energy
            + mu * mean_f relu(W(f) * sigma_max(M(f)) - 1)^2        (small-gain robust stability)

with S = (I - G K)^-1. Two uncertainty models, both from what the records say about the model:
- multiplicative (M = G K S, the complementary sensitivity): W = w_in inside w_lo..w_hi Hz (the
  band the records excite; w_in = sqrt(worst held-out path NMSE) = 0.39), w_out = 1 (100 %) outside;
- additive (M = K S): ||G_true - G|| <= w_in ||G(f)|| in band and max_f ||G(f)|| (1.4 V/V) outside.

Adam from K = 0; every 10 iterations the loop's spectral radius on `fir` is checked, and a step
that reaches r_max is undone (lr halved), so the frequency-domain cost always describes a stable
loop. The design is embedded in the 3 x 200 tanh actor (`embed_linear_map`, exact) and scored by
`agents.rl_common.quick_eval` on fir and on the rig emulator (sim1, 10 s after 2 s, seed 0). The
rig is never a design input.

    python experiments/sim2real/robust_fb.py            # the table in the README: 4-10 min per design on one core
    python experiments/sim2real/robust_fb.py '{"w_in": 0.3, "mu": 100}'   # one design
"""
import json
import sys
import time

import numpy as np
import torch

from agents.mlp import ActorMLP
from agents.rl_common import embed_linear_map, linear_loop_matrix, linear_loop_radius, quick_eval
from plants.registry import design_model_weights

torch.set_num_threads(1)
FS_HZ = 1000.0


def loop_radius(k_taps: np.ndarray, weights: np.ndarray) -> float:
    """Spectral radius of the loop u(n) = sum_k K_k y(n-k) with the FIR plant ``weights`` (4, 5, L)."""
    jac = np.transpose(k_taps, (1, 0, 2)).reshape(4, 200)          # J[a, 4(k-1)+s]
    return float(np.abs(np.linalg.eigvals(linear_loop_matrix(jac, weights))).max())


def design(w_in=0.39, w_out=1.0, w_lo=50.0, w_hi=60.0, additive=False, rho=0.05, mu=100.0,
           iters=3000, lr=3e-3, r_max=0.999, nf=2000, log=print) -> np.ndarray:
    """Returns K (50, 4 actuators, 4 sensors) V/V for lags 1..50."""
    w = torch.tensor(design_model_weights("fir"), dtype=torch.float64)   # (4, 5, 50)
    f = torch.arange(nf, dtype=torch.float64) * (FS_HZ / 2) / nf
    taps = w.shape[2]
    ph = torch.exp(-2j * np.pi * f[:, None] * torch.arange(taps)[None, :] / FS_HZ)
    G = torch.einsum("oaj,fj->foa", w[:, 1:, :].to(torch.complex128), ph)       # (F, 4, 4)
    ge = torch.einsum("oj,fj->fo", w[:, 0, :].to(torch.complex128), ph)         # (F, 4) exciter paths
    phk = torch.exp(-2j * np.pi * f[:, None] * torch.arange(1, 51)[None, :] / FS_HZ)
    band = (f >= 50) & (f <= 60)
    inside = (f >= w_lo) & (f <= w_hi)
    if additive:
        gn = torch.linalg.matrix_norm(G, ord=2)
        wf = torch.where(inside, w_in * gn, gn.max())
    else:
        wf = torch.where(inside, torch.tensor(w_in, dtype=torch.float64), torch.tensor(w_out, dtype=torch.float64))
    unc = (ge[band].abs() ** 2).sum(0)
    k = torch.zeros(50, 4, 4, dtype=torch.float64, requires_grad=True)
    opt = torch.optim.Adam([k], lr=lr)
    eye = torch.eye(4, dtype=torch.complex128)
    w_np = w.numpy()
    safe = k.detach().clone()
    for it in range(iters):
        if it % 10 == 0:
            r = loop_radius(k.detach().numpy(), w_np)
            if r >= r_max:
                with torch.no_grad():
                    k.copy_(safe)
                for group in opt.param_groups:
                    group["lr"] *= 0.5
                opt.state.clear()
            else:
                safe = k.detach().clone()
        kf = torch.einsum("fk,kas->fas", phk, k.to(torch.complex128))
        s = torch.linalg.inv(eye - G @ kf)
        ks = kf @ s
        yb = torch.einsum("fos,fs->fo", s[band], ge[band])
        ub = torch.einsum("fas,fs->fa", ks[band], ge[band])
        perf = ((yb.abs() ** 2).sum(0) / unc).mean()
        eff = rho * (ub.abs() ** 2).sum() / unc.sum()
        sv = torch.linalg.matrix_norm(ks if additive else G @ ks, ord=2)
        loss = perf + eff + mu * torch.relu(sv * wf - 1.0).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        log(f"  band reduction on fir {np.round(100 * (1 - ((yb.abs() ** 2).sum(0) / unc).sqrt()).numpy(), 1).tolist()} %, "
            f"max W*sigma {(sv * wf).max().item():.3f} at {f[(sv * wf).argmax()].item():.1f} Hz")
    return safe.numpy() if loop_radius(k.detach().numpy(), w_np) >= r_max else k.detach().numpy()


def to_actor(k_taps: np.ndarray) -> ActorMLP:
    actor = ActorMLP()
    embed_linear_map(actor, np.eye(200), np.transpose(k_taps, (0, 2, 1)).reshape(200, 4), scale=0.05)
    return actor.eval()


def score(cfg: dict) -> dict:
    t0 = time.time()
    actor = to_actor(design(**cfg))
    out = {"cfg": cfg, "design_s": round(time.time() - t0, 1), "loop_radius_fir": round(linear_loop_radius(actor)["radius"], 4)}
    for plant in ("fir", "rig"):
        ev = quick_eval(actor, plant, "sim1", seconds=10, warmup_s=2, seed=0, batch=1)
        out[plant] = {"rms_pct": [round(v, 1) for v in ev["rms_red_pct"]], "worst_peak_pct": round(ev["worst_psd_pct"], 1),
                      "bounded": ev["stable"]}
    return out


TABLE = [
    {"additive": True, "mu": 1000, "lr": 0.005},
    {"mu": 1000, "lr": 0.01, "iters": 4000},
    {"mu": 100, "w_lo": 48, "w_hi": 62, "w_in": 0.3, "iters": 1500},
    {"mu": 100, "lr": 0.01, "iters": 4000},
]

if __name__ == "__main__":
    for cfg in ([json.loads(sys.argv[1])] if len(sys.argv) > 1 else TABLE):
        print(json.dumps(score(cfg)), flush=True)
