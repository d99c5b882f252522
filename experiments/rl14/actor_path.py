"""Where the exact cost's descent takes the pure-DDPG actor, by parametrisation and optimiser: is the
48.5 Hz bound that every near-linear DDPG run meets (agents/policies/README.md, "A larger batch and a
looser bound") set by the critic, or by descending through the actor's network with Adam?

The near-linear actor of the arms (``actor_obs_scale`` 1, biases zero and untrained) has at obs = 0 the
Jacobian J = 2 W4 W3 W2 W1 (4, 200) V/V: a deep linear network (tanh'(0) = 1). Every mode below
descends the same exact steady-state training cost of the linear loop u = J obs on `fir`
(``experiments/rl10/exact_descent.py``: the 50-60 Hz exciter plus DRIVE_V of white drive noise), with
no learned critic and no shield, from the arm's initial actor (``agents.rl_common.make_actor``, seed SEED), and
stops when the loop's spectral radius passes RADIUS_MAX (the arm's bound, 0.9998):

    euclid    normalised steps of 0.01 on J itself (exact_descent.py's path, without its shield)
    adam-J    Adam on J itself (LR)
    adam-mlp  Adam on W1..W4 (LR), as the DDPG actor is trained
    sgd-mlp   normalised gradient steps on W1..W4 (parameter-space steepest descent)

Prints every EVERY steps |J|, the training cost's reduction, sim1's per-sensor RMS reduction and worst
PSD-peak reduction (linear-loop figures at sim1's tones), and the dominant pole; at the end, each of
Table 2's cells (sensor x tone). With GAMMA < 1 the
step follows instead the DPG direction an exact critic at that discount would give
(``experiments/rl10/horizon_gradient.py``): what a DDPG run at that gamma would do with a perfect critic.

    .venv/bin/python experiments/rl14/actor_path.py MODE [STEPS] [LR] [DRIVE_V] [SEED] [EVERY] [GAMMA] [OUT] [INIT]

DRIVE_V may be OUT_V/IN_V: white noise of OUT_V RMS outside 50-60 Hz and IN_V's density inside it.

With OUT (the -mlp modes), the network with its final weights (at a stop on the bound: the step that
passed it) is written as a policy file for ``avcbench evaluate`` (OUT '' writes nothing). With INIT, the descent starts
from that actor file (a near-linear arm's, biases zero) instead of the arm's initial actor.
"""
import sys

import numpy as np
import torch

sys.path.insert(0, "experiments/rl10")
from exact_descent import radius, responses, sensor_power, worst_peak  # noqa: E402
from horizon_gradient import dpg_gradient, setup  # noqa: E402

from agents.mlp import load_actor, save_actor  # noqa: E402
from agents.rl_common import OffPolicyConfig, make_actor  # noqa: E402
from plants.registry import design_model_weights  # noqa: E402
from plants.scenarios import SIM1_AMPS_V, SIM1_TONES_HZ  # noqa: E402

FS = 1000.0
RADIUS_MAX = 0.9998


def costs(drive_v: float, inband_v: float | None = None):
    """The training cost of the linear loop (exciter band + DRIVE_V white drive noise), sim1's tones.
    With ``inband_v`` the drive noise has that RMS density inside the exciter's 50-60 Hz band instead
    (the same density per Hz as white noise of that RMS), and DRIVE_V's outside it."""
    w = design_model_weights("fir")
    fb, phi_t = setup(w)                                             # the exciter's band, its power
    g, x, zk = responses(w, fb)
    fw = np.linspace(0.0, FS / 2, 4001)                               # 0.125 Hz grid for the broadband term
    gw, _, zw = responses(w, fw)
    wn = torch.full((len(fw),), drive_v ** 2 / len(fw))
    if inband_v is not None:
        wn[torch.from_numpy((fw >= 50.0) & (fw <= 60.0))] = inband_v ** 2 / len(fw)

    def train_cost(j):
        c = sensor_power(j, g, x, zk, phi_t).sum()
        return c + sensor_power(j, gw, gw, zw, wn).sum() if drive_v > 0 else c
    gt, xt, zt = responses(w, np.array(SIM1_TONES_HZ))
    tone_w = torch.tensor(SIM1_AMPS_V) ** 2 / 2
    return w, train_cost, (gt, xt, zt, tone_w), (fb, phi_t, fw, wn)


def print_cells(jac: torch.Tensor, gt, xt, zt) -> None:
    """Print the (4 sensors, 3 tones) PSD-peak reduction % of the linear loop at sim1's tones (Table 2's cells)."""
    kf = torch.einsum("alj,fl->faj", jac.reshape(4, 50, 4).to(torch.complex128), zt)
    y = torch.linalg.solve(torch.eye(4, dtype=torch.complex128) - gt @ kf, xt.unsqueeze(-1)).squeeze(-1)
    red = 100 * (1 - y.abs() ** 2 / xt.abs() ** 2)                     # (3 tones, 4 sensors)
    print("Table 2 cells (rows: sensors 1-4; columns: " + ", ".join(f"{f:g} Hz" for f in SIM1_TONES_HZ) + "):")
    for o in range(4):
        print("   " + "  ".join(f"{v:5.1f}" for v in red[:, o].tolist()))


def main(mode: str, steps: int, lr: float, drive_v: float, seed: int, every: int, gamma: float,
         out: str | None = None, init: str | None = None, inband_v: float | None = None) -> None:
    torch.set_default_dtype(torch.float32)   # exact_descent sets float64 on import; the actor is drawn
    torch.manual_seed(seed)                  # in float32, as `avcbench train --seed SEED` draws it
    cfg = OffPolicyConfig(actor_obs_scale=1.0)
    actor = make_actor(cfg).double()
    if init:    # start from a trained actor instead (its biases must be zero, as the arms' are)
        loaded, _ = load_actor(init)
        if any(m.bias.abs().max() > 0 for m in loaded.net if isinstance(m, torch.nn.Linear)) or loaded.obs_scale != 1.0:
            raise SystemExit(f"{init}: the linearisation J = 2 W4 W3 W2 W1 needs zero biases and obs_scale 1")
        actor.load_state_dict(loaded.state_dict())
    torch.set_default_dtype(torch.float64)
    w, train_cost, (gt, xt, zt, tone_w), (fb, phi_b, fw, wn) = costs(drive_v, inband_v)
    ws = [m.weight.detach().clone().requires_grad_(True) for m in actor.net if isinstance(m, torch.nn.Linear)]

    def jac_of(ws):
        j = ws[-1]
        for m in reversed(ws[:-1]):
            j = j @ m
        return 2.0 * actor.obs_scale * j

    jac_param = jac_of(ws).detach().clone().requires_grad_(True)
    params = ws if mode.endswith("mlp") else [jac_param]
    opt = torch.optim.Adam(params, lr=lr) if mode.startswith("adam") else None
    t0 = sensor_power(torch.zeros(4, 200), gt, xt, zt, tone_w)
    p0 = train_cost(torch.zeros(4, 200)).item()
    print(f"mode {mode}, lr {lr:g}, drive noise {drive_v:g} V"
          + ("" if inband_v is None else f" ({inband_v:g} V in 50-60 Hz)") + f", seed {seed}, bound {RADIUS_MAX}, "
          f"direction: {'the exact cost gradient' if gamma >= 1 else f'an exact gamma = {gamma:g} critic (DPG)'}")
    print(f"{'step':>6} {'|J|':>6} {'cost red %':>10}  sim1 RMS red % (4 sensors)  worst peak %   radius at Hz")

    def report(it, jac, cost, note=""):
        rms = 100 * (1 - torch.sqrt(sensor_power(jac, gt, xt, zt, tone_w) / t0))
        r, fr = radius(jac.numpy(), w)
        print(f"{it:6d} {jac.norm().item():6.3f} {100 * (1 - cost / p0):10.2f}  "
              + " ".join(f"{v:5.1f}" for v in rms.tolist()) + f"  {worst_peak(jac, gt, xt, zt):10.1f}"
              + f"   {r:.4f} at {fr:5.1f}{note}", flush=True)

    def cells(jac):
        print_cells(jac, gt, xt, zt)

    def save(jac):
        """With OUT (-mlp modes): the tanh actor with the current W1..W4 as a policy file, so that
        ``avcbench evaluate OUT`` scores the network itself, not its linearisation."""
        if not out or jac is None:
            return
        if not mode.endswith("mlp"):
            raise SystemExit("OUT needs an -mlp mode (the other modes move J, not the network)")
        lin = [m for m in actor.net if isinstance(m, torch.nn.Linear)]
        with torch.no_grad():
            for m, wk in zip(lin, ws):
                m.weight.copy_(wk)
        save_actor(out, actor.float(), "exact-descent", {"command": "experiments/rl14/actor_path.py " + " ".join(sys.argv[1:]),
                                                "seed": seed, "note": "exact-cost descent, not an avcbench train run"})
        print(f"wrote {out} (|J| {jac_of(ws).norm().item():.3f})")

    prev = None
    for it in range(steps + 1):
        jac = jac_of(ws) if mode.endswith("mlp") else jac_param
        cost = train_cost(jac)
        jd = jac.detach().clone()
        r, _ = radius(jd.numpy(), w)
        if r > RADIUS_MAX:
            report(it, jd, cost.item(), "  <- passes the bound")
            cells(jd)
            save(prev)
            return
        if it % every == 0:
            report(it, jd, cost.item())
        if gamma >= 1:
            grads = torch.autograd.grad(cost, params)
        else:   # the deterministic policy gradient an exact Q_gamma of the current loop would give
            d = dpg_gradient(jd, w, fb, phi_b, gamma)
            if drive_v > 0:
                d = d + dpg_gradient(jd, w, fw, wn, gamma, drive=True)
            grads = torch.autograd.grad(-(jac * d).sum(), params)
        with torch.no_grad():
            if opt is not None:
                for p, g in zip(params, grads):
                    p.grad = g
                opt.step()
            else:
                norm = torch.sqrt(sum((g ** 2).sum() for g in grads))
                for p, g in zip(params, grads):
                    p -= (0.01 if mode == "euclid" else lr) * g / norm
        prev = jd
    report(steps, prev, train_cost(prev).item(), "  (steps exhausted)")
    cells(prev)
    save(prev)


if __name__ == "__main__":
    a = sys.argv[1:]
    dv = (a[3] if len(a) > 3 else "0.1").split("/")     # DRIVE_V, or OUT_V/IN_V: IN_V inside 50-60 Hz
    main(a[0], int(a[1]) if len(a) > 1 else 2000, float(a[2]) if len(a) > 2 else 1e-5,
         float(dv[0]), int(a[4]) if len(a) > 4 else 1, int(a[5]) if len(a) > 5 else 50,
         float(a[6]) if len(a) > 6 else 1.0, (a[7] or None) if len(a) > 7 else None, (a[8] or None) if len(a) > 8 else None,
         float(dv[1]) if len(dv) > 1 else None)
