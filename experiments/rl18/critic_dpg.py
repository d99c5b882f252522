"""DDPG's actor step with a critic network fitted to the loop's truncated returns, on `fir`.

Session 16/17 (agents/policies/README.md): the score-function estimate g_t = eps_t (G_t - b_t) / sigma^2
(truncated returns G, horizon K, gamma 1, leave-one-out baseline b over 64 rows that share one exciter)
takes the arm's actor to Table 1 in 64 M plant-steps (``reinforce``). Each step uses only its own
R x 64 samples. This script asks whether a critic network Q(s, a), regressed on the same advantages
A_t = G_t - b_t over a FIFO replay of the last BUF samples, gives DDPG's actor step
-mean Q(s, mu(s)) a better direction per plant-step, the critic pooling many windows.

CRITIC:
  mlp     Q = tanh MLP 3 x 200 on [10 obs, a / WHITE_V] (the paper's critic, inputs normalised)
  compat  Q = V(s) + ((a - mu(s)) / WHITE_V)^T W (10 obs), V a 3 x 200 tanh MLP of the observation
          (the compatible critic of Silver et al. 2014 with linear features, fitted by regression)
The critic takes CSTEPS Adam steps (LRC) per iteration on batches of CBATCH replay samples, MSE to
A_t / A_scale (A_scale: the std of the first iteration's advantages). The actor then takes one Adam
step (LR) on DDPG's loss -mean Q(s, mu(s)) over CBATCH replay observations, in its small-signal form
(dQ/da at each state back-propagated through the actor's obs = 0 Jacobian, as ``reinforce``'s
``gradient=small-signal``). The shield is the arms' (0.9998 at obs = 0).

    .venv/bin/python experiments/rl18/critic_dpg.py ITERS CRITIC BUF CSTEPS CBATCH LRC LR [SEED] [EVERY] [OUT]
      [R 100] [K 300] [WHITE_V 0.1] [WARM 50]

WARM: iterations of critic fitting before the actor moves. Prints the figures of
``experiments/rl15/mc_dpg_path.py`` (linear loop on `fir`), plus the cosine between the critic's projected
gradient mean_t dQ/da(s_t) s_t^T and the same iteration's score-function estimate mean_t g_t s_t^T.
"""
import copy
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "rl14"))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "rl10"))
from actor_path import costs, print_cells  # noqa: E402
from exact_descent import radius, sensor_power, worst_peak  # noqa: E402

from agents.mlp import load_actor, save_actor  # noqa: E402
from agents.rl_common import N_ACT, OBS_DIM, OffPolicyConfig, make_actor  # noqa: E402
from plants.envs import make_env  # noqa: E402

ROWS = 64
RADIUS_MAX = 0.9998



def main(iters: int, critic: str = "compat", buf: int = 256_000, csteps: int = 4, cbatch: int = 2048,
         lrc: float = 1e-3, lr: float = 3e-5, seed: int = 1, every: int = 100, out: str | None = None,
         r_steps: int = 100, horizon: int = 300, white_v: float = 0.1, warm: int = 50, threads: int = 1) -> None:
    torch.set_num_threads(threads)
    torch.set_default_dtype(torch.float32)
    torch.manual_seed(seed)
    cfg = OffPolicyConfig(actor_obs_scale=1.0)
    actor = make_actor(cfg)
    params = [m.weight for m in actor.net if isinstance(m, torch.nn.Linear)]
    opt = torch.optim.Adam(params, lr=lr)
    torch.manual_seed(10_000 + seed)
    if critic == "mlp":
        qnet = torch.nn.Sequential(torch.nn.Linear(OBS_DIM + N_ACT, 200), torch.nn.Tanh(), torch.nn.Linear(200, 200),
                                   torch.nn.Tanh(), torch.nn.Linear(200, 200), torch.nn.Tanh(), torch.nn.Linear(200, 1))
        cparams = list(qnet.parameters())

        def q_fn(o, da):                     # da = (a - mu(s)) / white_v; the mlp sees a itself
            return qnet(torch.cat([10 * o, da + mu_scaled(o)], -1)).squeeze(-1)
    elif critic == "compat":
        vnet = torch.nn.Sequential(torch.nn.Linear(OBS_DIM, 200), torch.nn.Tanh(), torch.nn.Linear(200, 200),
                                   torch.nn.Tanh(), torch.nn.Linear(200, 200), torch.nn.Tanh(), torch.nn.Linear(200, 1))
        wmat = torch.nn.Parameter(torch.zeros(N_ACT, OBS_DIM))
        cparams = list(vnet.parameters()) + [wmat]

        def q_fn(o, da):
            return vnet(10 * o).squeeze(-1) + ((da @ wmat) * (10 * o)).sum(-1)
    else:
        raise SystemExit(f"CRITIC must be mlp or compat, got {critic!r}")
    copt = torch.optim.Adam(cparams, lr=lrc)

    def mu_scaled(o):
        with torch.no_grad():
            return actor(o) / white_v

    torch.set_default_dtype(torch.float64)
    w, train_cost, (gt, xt, zt, tone_w), _ = costs(white_v)
    t0 = sensor_power(torch.zeros(4, 200), gt, xt, zt, tone_w)
    p0 = train_cost(torch.zeros(4, 200)).item()
    torch.set_default_dtype(torch.float32)

    def jac_now():
        return torch.autograd.functional.jacobian(lambda o: actor(o), torch.zeros(OBS_DIM)).double()

    def jac_graph():
        return torch.autograd.functional.jacobian(lambda o: actor(o), torch.zeros(OBS_DIM), create_graph=True,
                                                  vectorize=True)

    def true_descent(jac):
        j = jac.clone().requires_grad_(True)
        (gr,) = torch.autograd.grad(train_cost(j), j)
        return -gr

    def cosine(a, b):
        a, b = a.double().flatten(), b.double().flatten()
        return float(a @ b / (a.norm() * b.norm() + 1e-300))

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
    cum = [np.zeros(ROWS)]
    rb_obs = torch.zeros(buf, OBS_DIM)
    rb_eps = torch.zeros(buf, N_ACT)
    rb_adv = torch.zeros(buf)
    filled, head = 0, 0
    accepted = copy.deepcopy(actor.state_dict())
    n, rejected, start, a_scale, cos_hist, closs = 0, 0, time.time(), None, [], []
    sum_q = sum_sf = None
    print(f"critic DPG ({critic}): {ROWS} rows, {r_steps} samples per iteration, replay {buf}, critic {csteps} x "
          f"{cbatch} at {lrc:g}, actor Adam {lr:g}, white {white_v:g} V, horizon {horizon}, seed {seed}, warm {warm}")
    print(f"{'iter':>6} {'M steps':>8} {'wall s':>6} {'|J|':>6} {'cost red %':>10}  sim1 RMS red % (4 sensors)  "
          f"worst peak %   radius at Hz   [cos(critic, sampled) mean; critic loss]")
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
        first = n - horizon - r_steps
        if first < 0:
            continue
        ts = np.arange(first, n - horizon)
        g_ret = np.stack([cum[t + horizon] - cum[t] for t in ts])
        adv = g_ret - (g_ret.sum(1, keepdims=True) - g_ret) / (ROWS - 1)
        if a_scale is None:
            a_scale = float(adv.std())
        idx = torch.from_numpy(ts % keep)
        o_new = obs_ring[idx].reshape(-1, OBS_DIM)
        e_new = eps_ring[idx].reshape(-1, N_ACT)
        a_new = torch.from_numpy(adv / a_scale).float().reshape(-1)
        m = o_new.shape[0]
        pos = (head + torch.arange(m)) % buf
        rb_obs[pos], rb_eps[pos], rb_adv[pos] = o_new, e_new, a_new
        head, filled = (head + m) % buf, min(buf, filled + m)
        # the critic: regression on the advantages (the drive offsets as the actor of their sample had them)
        for _ in range(csteps):
            j = torch.randint(filled, (cbatch,))
            qv = q_fn(rb_obs[j], rb_eps[j] / white_v)
            lossc = (qv - rb_adv[j]).pow(2).mean()
            copt.zero_grad()
            lossc.backward()
            copt.step()
        closs.append(float(lossc.detach()))
        # DDPG's actor step: dQ/da at (s, mu(s)) on replay states, through the obs = 0 Jacobian
        j = torch.randint(filled, (cbatch,))
        os_ = rb_obs[j]
        da = torch.zeros(cbatch, N_ACT, requires_grad=True)
        qa = q_fn(os_, da).sum()
        (dq,) = torch.autograd.grad(qa, da)
        gq = (dq / white_v).T @ os_ / cbatch
        g_sf = (e_new * a_new.unsqueeze(-1)).T @ o_new / m / white_v ** 2
        cos_hist.append(float((gq * g_sf).sum() / (gq.norm() * g_sf.norm() + 1e-30)))
        sum_q = gq if sum_q is None else sum_q + gq
        sum_sf = g_sf if sum_sf is None else sum_sf + g_sf
        if it > warm:
            loss = -(jac_graph() * gq).sum()
            opt.zero_grad()
            loss.backward()
            opt.step()
            if radius(jac_now().numpy(), w)[0] > RADIUS_MAX:
                actor.load_state_dict(accepted)
                opt.state.clear()
                rejected += 1
            else:
                accepted = copy.deepcopy(actor.state_dict())
        if it % every == 0 or it == iters:
            jn = jac_now()
            td_ = true_descent(jn)
            report(it, n * ROWS, time.time() - start, jn,
                   f"   [{np.mean(cos_hist):+.3f}; {np.mean(closs):.4f}] true-cos now {cosine(gq, td_):+.3f}, "
                   f"interval means: critic {cosine(sum_q, td_):+.3f}, sampled {cosine(sum_sf, td_):+.3f}"
                   + (f"  ({rejected} rejected)" if rejected else ""))
            cos_hist, closs, sum_q, sum_sf = [], [], None, None
    print_cells(jac_now(), gt, xt, zt)
    if out:
        save_actor(out, actor, "critic-dpg", {"command": "experiments/rl18/critic_dpg.py " + " ".join(sys.argv[1:]),
                                            "seed": seed, "note": "DPG with a returns-fitted critic, not an avcbench train run"})
        print(f"wrote {out}")


if __name__ == "__main__":
    a = sys.argv[1:]
    conv = [int, str, int, int, int, float, float, int, int, lambda v: v or None, int, int, float, int, int]
    main(*(f(v) for f, v in zip(conv, a)))
