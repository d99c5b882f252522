"""The pure-DDPG actor moved by a deterministic policy gradient whose critic is a Monte-Carlo fit, on `fir`.

`sampled_direction.py` (this folder) found that at the actor where the pure-DDPG arms stop, the learned
critic's action gradient points uphill (cos -0.15 with the true descent), while the score-function
estimate from the loop's own returns, with the common-random-numbers baseline, points downhill at cos
+0.93 from 256,000 samples. This script asks whether that estimate, used as the critic of a
deterministic policy gradient, carries the actor to the paper's tables, and at what cost in samples.

The actor is the arm's (``avcbench train ddpg --seed SEED`` with ``actor_obs_scale`` 1, weights only
trained, biases zero). ROWS = 64 rows of `fir` share one exciter realisation of the training exciter
(``exciter_groups`` 1); each row's drives are mu(obs) + eps, eps white, WHITE_V V RMS per drive. Every
iteration steps the loop R samples; the R x 64 samples whose return G_t = sum_{k<K} r_{t+k} (reward
-sum y^2, gamma 1, truncated at K) has just completed give the per-sample action-gradient estimate

    g_t = eps_t (G_t - b_t) / WHITE_V^2,   b_t the mean return of the other rows at t (leave-one-out),

i.e. the compatible critic Q(s, a) = V(s) + (a - mu(s))^T g fitted by Monte Carlo (Silver et al. 2014,
"Deterministic policy gradient algorithms", section 4.3). The actor takes one Adam step (LR) on
-mean mu(obs_t) . g_t, as DDPG's actor loss -Q(s, mu(s)) would with that critic. Its gradient,
-mean (d mu/d theta)^T eps_t (G_t - b_t) / WHITE_V^2, is also the score-function (REINFORCE, Williams
1992) gradient of the Gaussian exploration policy N(mu(s), WHITE_V^2 I): a policy gradient with
truncated returns and the rows' leave-one-out baseline, no critic network, no replay, no model. The samples are K
samples old (the actor of K / R iterations before). A shield as the arms' (``loop_radius_max``
0.9998, checked every iteration on the actor's linearisation at obs = 0) rejects a step whose loop
passes the bound and clears Adam's moments.

Prints every EVERY iterations the plant-steps so far, wall time, |J|, the training cost's reduction,
the linear loop's sim1 RMS and worst PSD-peak reductions and its dominant pole
(``experiments/rl14/actor_path.py``'s figures), and at the end Table 2's cells; with OUT, the final
actor is written as a policy file for ``avcbench evaluate``.

    .venv/bin/python experiments/rl15/mc_dpg_path.py ITERS [R] [LR] [WHITE_V] [K] [SEED] [EVERY] [OUT] [INIT] \
        [GRAD] [SHIELD_EVERY] [THREADS]

With INIT (an earlier run's OUT) the actor starts from that file instead; Adam's moments and the loop
start afresh, so ITERS more iterations from INIT are not the same as one run of the sum.

Cost (session 17, measured on the 2-vCPU VM, one thread): per iteration, 42 ms of loop steps, 212 ms
of the actor's forward and backward over the 6,400 samples and 100 ms of the shield's eigenvalues.
GRAD = ``lin`` replaces the backward over the samples by the small-signal form of the same loss:
for an actor u = J obs, -mean mu(obs_t) . g_t = -<J, mean g_t obs_t^T>, so the step back-propagates
that (4, 200) matrix through the actor's obs = 0 Jacobian J(theta) (the Jacobian every shield and the
sim1 figures here use). It is the exact gradient for a linear actor and, for the near-linear one
(biases zero, tanh odd), the gradient of its linearisation; still model-free (samples, drive noise and
returns only). SHIELD_EVERY = S checks the bound every S iterations and a rejection goes back to the
last checked actor. THREADS sets torch's threads.

    ... [OUT] [INIT] [GRAD net|lin] [SHIELD_EVERY 1] [THREADS 1]
"""
import copy
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "rl14"))
from actor_path import costs, print_cells  # noqa: E402
from exact_descent import radius, sensor_power, worst_peak  # noqa: E402

from agents.mlp import load_actor, save_actor  # noqa: E402
from agents.rl_common import N_ACT, OBS_DIM, OffPolicyConfig, make_actor  # noqa: E402
from plants.envs import make_env  # noqa: E402

ROWS = 64
RADIUS_MAX = 0.9998


def main(iters: int, r_steps: int = 100, lr: float = 1e-5, white_v: float = 0.1, horizon: int = 1500,
         seed: int = 1, every: int = 50, out: str | None = None, init: str | None = None, grad: str = "net",
         shield_every: int = 1, threads: int = 1) -> None:
    if grad not in ("net", "lin"):
        raise SystemExit(f"GRAD must be net or lin, got {grad!r}")
    torch.set_num_threads(threads)
    torch.set_default_dtype(torch.float32)
    torch.manual_seed(seed)
    cfg = OffPolicyConfig(actor_obs_scale=1.0)
    actor = make_actor(cfg)
    if init:    # go on from an earlier run's OUT (Adam's moments start afresh; the loop starts from rest)
        actor.load_state_dict(load_actor(init)[0].state_dict())
    params = [m.weight for m in actor.net if isinstance(m, torch.nn.Linear)]
    opt = torch.optim.Adam(params, lr=lr)
    torch.set_default_dtype(torch.float64)
    w, train_cost, (gt, xt, zt, tone_w), _ = costs(white_v)
    t0 = sensor_power(torch.zeros(4, 200), gt, xt, zt, tone_w)
    p0 = train_cost(torch.zeros(4, 200)).item()
    torch.set_default_dtype(torch.float32)

    def jac_now():
        return torch.autograd.functional.jacobian(lambda o: actor(o), torch.zeros(OBS_DIM)).double()

    def jac_graph():    # (4, 200) d mu / d obs at obs = 0, differentiable in the weights
        return torch.autograd.functional.jacobian(lambda o: actor(o), torch.zeros(OBS_DIM), create_graph=True,
                                                  vectorize=True)

    def report(it, steps, wall, jac, note=""):
        rms = 100 * (1 - torch.sqrt(sensor_power(jac, gt, xt, zt, tone_w) / t0))
        rad, fr = radius(jac.numpy(), w)
        print(f"{it:6d} {steps / 1e6:8.2f} {wall:6.0f} {jac.norm().item():6.3f} {100 * (1 - train_cost(jac).item() / p0):10.2f}  "
              + " ".join(f"{v:5.1f}" for v in rms.tolist()) + f"  {worst_peak(jac, gt, xt, zt):10.1f}"
              + f"   {rad:.4f} at {fr:5.1f}{note}", flush=True)

    env = make_env("fir", batch_size=ROWS, scenario="noise", seed=5000 + seed, max_steps=10**9, exciter_groups=1)
    gen = torch.Generator().manual_seed(6000 + seed)
    td = env.reset()
    keep = horizon + r_steps
    obs_ring = torch.zeros(keep, ROWS, OBS_DIM)
    eps_ring = torch.zeros(keep, ROWS, N_ACT)
    cum = [np.zeros(ROWS)]                         # cum[t] = sum_{j<t} r_j per row (float64)
    accepted = copy.deepcopy(actor.state_dict())
    n, rejected, start = 0, 0, time.time()
    print(f"MC-compatible DPG: {ROWS} rows, {r_steps} samples per iteration, Adam lr {lr:g}, white drive noise "
          f"{white_v:g} V, horizon {horizon}, seed {seed}, bound {RADIUS_MAX}")
    print(f"{'iter':>6} {'M steps':>8} {'wall s':>6} {'|J|':>6} {'cost red %':>10}  sim1 RMS red % (4 sensors)  "
          f"worst peak %   radius at Hz")
    report(0, 0, 0.0, jac_now())
    for it in range(1, iters + 1):
        with torch.no_grad():
            for _ in range(r_steps):
                o = td.get("observation")
                eps = white_v * torch.randn(ROWS, N_ACT, generator=gen)
                td.set("action", (actor(o) + eps).clamp(-2.0, 2.0))
                nxt, td = env.step_and_maybe_reset(td)
                obs_ring[n % keep], eps_ring[n % keep] = o, eps
                y = nxt.get(("next", "observation"))[:, :N_ACT].double().numpy()
                cum.append(cum[-1] - (y ** 2).sum(-1))
                n += 1
        first = n - horizon - r_steps                  # the samples t in [first, n - horizon) just completed
        if first >= 0:
            ts = np.arange(first, n - horizon)
            g_ret = np.stack([cum[t + horizon] - cum[t] for t in ts])           # (R, ROWS)
            adv = g_ret - (g_ret.sum(1, keepdims=True) - g_ret) / (ROWS - 1)
            idx = torch.from_numpy(ts % keep)
            g = eps_ring[idx] * torch.from_numpy(adv).float().unsqueeze(-1) / white_v ** 2
            if grad == "net":
                loss = -(actor(obs_ring[idx].reshape(-1, OBS_DIM)) * g.reshape(-1, N_ACT)).sum(-1).mean()
            else:
                gm = g.reshape(-1, N_ACT).T @ obs_ring[idx].reshape(-1, OBS_DIM) / g.shape[0] / g.shape[1]
                loss = -(jac_graph() * gm).sum()
            opt.zero_grad()
            loss.backward()
            opt.step()
            if it % shield_every == 0:
                if radius(jac_now().numpy(), w)[0] > RADIUS_MAX:
                    actor.load_state_dict(accepted)
                    opt.state.clear()
                    rejected += 1
                else:
                    accepted = copy.deepcopy(actor.state_dict())
        if it % every == 0 or it == iters:
            report(it, n * ROWS, time.time() - start, jac_now(), f"  ({rejected} steps rejected)" if rejected else "")
    print_cells(jac_now(), gt, xt, zt)
    if out:
        save_actor(out, actor, "mc-dpg", {"command": "experiments/rl15/mc_dpg_path.py " + " ".join(sys.argv[1:]),
                                        "seed": seed, "note": "MC-compatible DPG, not an avcbench train run"})
        print(f"wrote {out}")


if __name__ == "__main__":
    a = sys.argv[1:]
    conv = [int, int, float, float, int, int, int, lambda v: v or None, lambda v: v or None, str, int, int]
    main(*(f(v) for f, v in zip(conv, a)))
