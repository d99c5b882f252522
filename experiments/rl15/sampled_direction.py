"""How much of the loop's own data a model-free estimate of the actor's gradient needs on `fir`.

Session 14 (agents/policies/README.md, "What the same actor does with an exact critic") found that the
pure-DDPG actor passes Table 1 when it follows the exact cost's gradient, and that what holds the
learned critics back is the state-dependent part of dQ/da. This script asks whether that part can be
estimated from data directly, without a critic network: at an actor mu (a checkpoint's, or the one
``avcbench train ddpg --seed 1`` draws), ROWS rows of the loop on `fir` share one exciter realisation
(the training's common random numbers, ``exciter_groups`` 1) and each row's drives carry its own white
exploration noise eps of WHITE_V V RMS. With G_t the return of row b from step t (reward -sum y^2,
discount GAMMA, truncated at K samples) and b_t the mean of the other rows' returns (leave-one-out:
independent of row b's eps_t), the score-function estimate of the projected action gradient is

    M_sf = sum_{t,b} eps_t (G_t - b_t) obs_t^T / (sigma^2 N)      (4, 200),

whose expectation is E[dQ_gamma/da obs^T] at a = mu(s) for a linear loop (eps independent of s). Printed against the true descent direction of the
steady-state cost (gamma 1, drive noise counted), and against the exact action gradient along the same
trajectory (``experiments/rl11/critic_direction.py``'s reference), for growing fractions of the data.

    .venv/bin/python experiments/rl15/sampled_direction.py CKPT|ACTOR.pt|init ROWS STEPS [WHITE_V] [GAMMA]
"""
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "rl11"))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "rl14"))
from actor_path import costs  # noqa: E402
from critic_direction import closed_loop_impulse  # noqa: E402
from exact_descent import pole_gradients, radius  # noqa: E402

from agents import ddpg  # noqa: E402
from agents.mlp import load_actor  # noqa: E402
from agents.rl_common import (HISTORY, N_ACT, OBS_DIM, OffPolicyConfig, config_from_dict, linear_loop_matrix,  # noqa: E402
                              load_checkpoint, make_actor)
from plants.envs import make_env  # noqa: E402

FS = 1000.0
WARM = 3000
K = 1500


def load_agent(which: str):
    """(actor, critic or None, critic takes past drives)"""
    torch.set_default_dtype(torch.float32)
    if which == "init":
        torch.manual_seed(1)
        return make_actor(OffPolicyConfig(actor_obs_scale=1.0)), None, False
    if which.endswith(".pt"):       # an actor file (e.g. mc_dpg_path.py's OUT): no critic to compare
        return load_actor(which)[0], None, False
    payload = load_checkpoint(which, "ddpg")
    cfg = config_from_dict(ddpg.DDPGConfig, payload["config"])
    parts = ddpg.make_agent(cfg)
    loss = parts["loss"]
    loss.load_state_dict(payload["state"]["loss"])
    loss.actor_network_params.to_module(loss.actor_network)
    loss.value_network_params.to_module(loss.value_network)
    return parts["actor"], parts["critic"], bool(cfg.critic_past_actions)


def main(which: str, rows: int, steps: int, white_v: float = 0.1, gamma: float = 1.0) -> None:
    actor, critic, with_past = load_agent(which)
    jac = torch.autograd.functional.jacobian(lambda o: actor(o), torch.zeros(OBS_DIM)).double().numpy()
    w, train_cost, _, _ = costs(white_v)
    r, fr = radius(jac, w)
    print(f"{which}: |J| {np.linalg.norm(jac):.3f}, radius {r:.4f} at {fr:.1f} Hz; {rows} rows x {steps} "
          f"steps, white drive noise {white_v} V, gamma {gamma}, horizon {K}")
    env = make_env("fir", batch_size=rows, scenario="noise", seed=4242, max_steps=10**9, exciter_groups=1)
    gen = torch.Generator().manual_seed(4243)
    td = env.reset()
    obs_l, eps_l, ys = [], [], []
    past = torch.zeros(rows, HISTORY * N_ACT)
    dq_l = []
    with torch.no_grad():
        for n in range(WARM + steps + K):
            o = td.get("observation")
            eps = white_v * torch.randn(rows, N_ACT, generator=gen)
            mu = actor(o)
            u = (mu + eps).clamp(-2.0, 2.0)
            td.set("action", u)
            out, td = env.step_and_maybe_reset(td)
            if n >= WARM:
                if n < WARM + steps:
                    obs_l.append(o.double().numpy())
                    if critic is not None:      # the learned critic's action gradient at a = mu(s)
                        with torch.enable_grad():
                            a = mu.clone().requires_grad_(True)
                            q = critic(o, a, *([past] if with_past else []))
                            dq_l.append(torch.autograd.grad(q.sum(), a)[0].double().numpy())
                eps_l.append(eps.double().numpy())
                ys.append(out.get(("next", "observation"))[:, :N_ACT].double().numpy())
            past = torch.cat([u, past[:, :-N_ACT]], 1)
    s = np.stack(obs_l)                                        # (T, B, 200)
    e = np.stack(eps_l)                                        # (T + K, B, 4)
    y = np.stack(ys)                                           # (T + K, B, 4): y[t] the sensors after drive t
    rew = -(y ** 2).sum(-1)                                    # (T + K, B)
    disc = gamma ** np.arange(K)
    # G_t = sum_k gamma^k r_{t+k}, by a convolution along time for every row
    g_ret = np.stack([np.convolve(rew[:, b], disc[::-1], mode="valid")[:steps] for b in range(rows)], 1)
    adv = g_ret - (g_ret.sum(1, keepdims=True) - g_ret) / (rows - 1)      # minus the others' mean
    # the exact action gradient along the trajectory (the model's closed-loop responses)
    h = closed_loop_impulse(jac, w, K)
    g_exact = np.zeros((steps, rows, N_ACT))
    for k in range(K):
        g_exact += gamma ** k * np.einsum("oa,nbo->nba", h[k], y[k:k + steps])
    g_exact *= -2.0
    ec = e[:steps]
    j = torch.from_numpy(jac).requires_grad_(True)
    true_desc = -torch.autograd.grad(train_cost(j), j)[0].numpy()

    def cos(a, b):
        return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))
    dq = np.stack(dq_l) if dq_l else None
    print(f"{'samples (rows x steps)':>24} {'M_sf vs true':>13} {'M_sf vs exact-traj':>19} {'exact-traj vs true':>19}"
          + (f" {'critic vs true':>15}" if dq is not None else ""))
    for frac in (1 / 16, 1 / 8, 1 / 4, 1 / 2, 1):
        t = max(1, int(steps * frac))
        m_sf = np.einsum("tba,tb,tbs->as", ec[:t], adv[:t], s[:t]) / white_v ** 2
        m_ex = np.einsum("tba,tbs->as", g_exact[:t], s[:t])
        m_cr = np.einsum("tba,tbs->as", dq[:t], s[:t]) if dq is not None else None
        print(f"{rows * t:>24d} {cos(m_sf, true_desc):>+13.3f} {cos(m_sf, m_ex):>+19.3f} {cos(m_ex, true_desc):>+19.3f}"
              + (f" {cos(m_cr, true_desc):>+15.3f}" if dq is not None else ""))
    print(f"|M_sf| / |M_exact-traj| (all samples): {np.linalg.norm(m_sf) / np.linalg.norm(m_ex):.3g}")
    ev = np.linalg.eigvals(linear_loop_matrix(jac, w))
    poles = sorted({(round(float(abs(v)), 4), round(float(abs(np.angle(v))) * FS / (2 * np.pi), 1))
                    for v in ev if abs(v) > 0.99}, reverse=True)
    grads = pole_gradients(jac, w, 0.99)
    print(f"poles > 0.99 (modulus, Hz): {poles}; d|pole|/d(unit step) x1e3 along each direction (> 0 outwards):")
    for name, d in [("true descent", true_desc), ("exact along the trajectory", m_ex), ("score function, all samples", m_sf)] \
            + ([("learned critic", m_cr)] if dq is not None else []):
        u = d / np.linalg.norm(d)
        print(f"   {name:<30} " + " ".join(f"{1e3 * float((gr * u).sum()):+8.2f}" for gr in grads))


if __name__ == "__main__":
    a = sys.argv[1:]
    main(a[0], int(a[1]), int(a[2]), *(float(v) for v in a[3:5]))
