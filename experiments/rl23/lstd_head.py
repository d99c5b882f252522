"""An LSTD-Q fit of a DDPG critic's linear head at a checkpoint: does a least-squares TD solution get
the state-dependent part of dQ/da right where the SGD-trained critic does not?

Sessions 14-15 (agents/policies/README.md) found that what holds pure DDPG back is the critic's
action gradient: the actor, its network and Adam pass Table 1 when moved down the true cost. The
untried item of "What to try next" was an LSTD-Q fit of the head. This script does the shallow
update of LS-DQN (Levine et al. 2017) on a trained critic: the hidden layers stay as trained, and the
linear parts of Q (the last layer on the last hidden layer's 200 units, its bias, and the bilinear
head a^T W obs) are solved by LSTD-Q on the loop's own data at the checkpoint's actor:

    phi_t = features(obs_t, a_t, past_t),  phi'_t = features(obs_{t+n}, mu(obs_{t+n}), past_{t+n}),
    (sum phi_t (phi_t - gamma^n phi'_t)^T + lam I) w = sum phi_t G_t,  G_t = sum_{k<n} gamma^k r_{t+k}

with the checkpoint's gamma and n_step, its reward scale, and its leave-one-out reward across the rows
(common random numbers, as in training). The loop is run as critic_direction.py runs it (ROWS rows,
the training exciter, the run's white drive noise; STEPS samples after a warm-up). Printed, as there:
the cosine with the true descent of the steady-state cost and how a unit step along each direction
moves the loop poles above 0.99, for the learned critic, the LSTD-refitted one (two ridge levels; the
two halves of the rows separately), and the exact gamma direction along the same trajectory.

With ``--extend`` the fitted head also gets the features the bilinear head lacks: a (x) past drives
(800) and a_i a_j (10), so that dQ/da can be linear in the whole loop state the critic sees.

    .venv/bin/python experiments/rl23/lstd_head.py [--extend] CKPT [ROWS] [STEPS]
"""
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "rl10"))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "rl11"))
from critic_direction import closed_loop_impulse  # noqa: E402
from exact_descent import FS, pole_gradients, radius, responses, sensor_power  # noqa: E402

from agents import ddpg  # noqa: E402
from agents.rl_common import (HISTORY, N_ACT, OBS_DIM, config_from_dict, leave_one_out,  # noqa: E402
                              load_checkpoint, resolve_reward_scale)
from plants.envs import make_env  # noqa: E402
from plants.registry import design_model_weights  # noqa: E402

WARM = 3000
K = 1500
EXTEND = False


def features(critic, obs, act, past):
    """The critic's linear-in-parameters part at (obs, act, past): [last hidden layer (200), 1, the
    bilinear head's a (x) obs features (4 x 200)] (N, 1001), and a function giving Q from weights."""
    o, a = obs * critic.obs_scale, act / critic.action_scale_v
    x = torch.cat([o, a, past / critic.action_scale_v], -1)
    hidden = critic.net[:-1](x)
    hs = critic.head_scale
    bil = ((a * hs)[:, :, None] * (o * hs)[:, None, :]).reshape(len(obs), -1)
    parts = [hidden, torch.ones(len(obs), 1), bil]
    if EXTEND:   # what the bilinear head lacks: a (x) past drives, and a's curvature a_i a_j
        parts.append(((a * hs)[:, :, None] * (past / critic.action_scale_v * hs)[:, None, :]).reshape(len(obs), -1))
        iu = torch.triu_indices(N_ACT, N_ACT)
        parts.append((a[:, :, None] * a[:, None, :])[:, iu[0], iu[1]])
    return torch.cat(parts, -1)


def weights_of(critic):
    last = critic.net[-1]
    w = torch.cat([last.weight[0], last.bias, critic.bilinear.weight[0].reshape(-1)]).detach().double()
    if EXTEND:
        w = torch.cat([w, torch.zeros(N_ACT * HISTORY * N_ACT + N_ACT * (N_ACT + 1) // 2, dtype=torch.float64)])
    return w


def main(ckpt: str, rows: int = 64, steps: int = 4000) -> None:
    torch.set_default_dtype(torch.float32)
    payload = load_checkpoint(ckpt, "ddpg")
    cfg = config_from_dict(ddpg.DDPGConfig, payload["config"])
    if not (cfg.critic_bilinear and cfg.critic_past_actions) or cfg.critic_concave or cfg.critic_quadratic:
        raise SystemExit("this script refits the bilinear head with past drives (the arm's critic)")
    parts = ddpg.make_agent(cfg)
    parts["loss"].load_state_dict(payload["state"]["loss"])
    loss = parts["loss"]
    actor, critic = parts["actor"], parts["critic"]
    loss.actor_network_params.to_module(loss.actor_network)
    loss.value_network_params.to_module(loss.value_network)
    gamma, white_v, n = float(cfg.gamma), float(cfg.explore_white_v), int(cfg.n_step)
    scale = float(payload["extra"]["reward_scale"]) if "reward_scale" in payload.get("extra", {}) \
        else resolve_reward_scale(cfg)
    w = design_model_weights("fir")
    jac = torch.autograd.functional.jacobian(lambda o: actor(o), torch.zeros(OBS_DIM)).double().numpy()
    r, fr = radius(jac, w)
    print(f"{ckpt}: gamma {gamma}, n_step {n}, explore_white_v {white_v} V; |J| {np.linalg.norm(jac):.3f}, "
          f"radius {r:.4f} at {fr:.1f} Hz")

    # -- the loop as trained: common exciter, own white drive noise per row ------------------------
    env = make_env("fir", batch_size=rows, scenario="noise", seed=4242, max_steps=10**9, exciter_groups=1)
    gen = torch.Generator().manual_seed(4243)
    td = env.reset()
    past = torch.zeros(rows, HISTORY * N_ACT)
    obs_l, past_l, act_l, rew_l, ys = [], [], [], [], []
    total = WARM + steps + max(K, n)
    with torch.no_grad():
        for t in range(total):
            o = td.get("observation")
            u = (actor(o) + white_v * torch.randn(rows, N_ACT, generator=gen)).clamp(-2.0, 2.0)
            td.set("action", u)
            out, td = env.step_and_maybe_reset(td)
            if t >= WARM:
                obs_l.append(o.clone())
                past_l.append(past.clone())
                act_l.append(u.clone())
                rew_l.append(out.get(("next", "reward"))[:, 0].clone())
                ys.append(out.get(("next", "observation"))[:, :N_ACT].double().numpy())
            past = torch.cat([u, past[:, :-N_ACT]], 1)
    obs, pasts, acts = torch.stack(obs_l), torch.stack(past_l), torch.stack(act_l)    # (T, B, .)
    rew = torch.stack(rew_l).double()                                                  # (T, B)
    if cfg.cross_row_reward:
        rew = leave_one_out(rew.T, 1).T
    rew = rew * scale

    # -- LSTD-Q on the n-step targets ----------------------------------------------------------------
    disc = gamma ** torch.arange(n, dtype=torch.float64)
    g_n = torch.stack([(rew[t:t + n] * disc[:, None]).sum(0) for t in range(steps)])   # (steps, B)
    with torch.no_grad():
        phi = features(critic, obs[:steps].reshape(-1, OBS_DIM), acts[:steps].reshape(-1, N_ACT),
                       pasts[:steps].reshape(-1, HISTORY * N_ACT)).double()
        o2 = obs[n:n + steps].reshape(-1, OBS_DIM)
        phi2 = features(critic, o2, actor(o2), pasts[n:n + steps].reshape(-1, HISTORY * N_ACT)).double()
    y = g_n.reshape(-1)
    half = steps * rows // 2
    row_half = torch.arange(steps * rows) % rows < rows // 2      # rows 1-B/2 against the rest
    w_trained = weights_of(critic)
    res_trained = float(((phi - gamma ** n * phi2) @ w_trained - y).pow(2).mean() / y.var())
    print(f"trained head: TD residual / var(G) {res_trained:.3f}")
    fits = {}
    for lam_rel in (1e-6, 1e-3):
        for name, sel in (("all rows", torch.ones_like(row_half)), ("rows 1-half", row_half), ("rows 2nd half", ~row_half)):
            p, p2, yy = phi[sel], phi2[sel], y[sel]
            a_mat = p.T @ (p - gamma ** n * p2)
            lam = lam_rel * float(torch.trace(p.T @ p)) / p.shape[1]
            wl = torch.linalg.solve(a_mat + lam * torch.eye(p.shape[1], dtype=torch.float64), p.T @ yy)
            fits[(lam_rel, name)] = wl
        res = float(((phi - gamma ** n * phi2) @ fits[(lam_rel, "all rows")] - y).pow(2).mean() / y.var())
        print(f"LSTD head, ridge {lam_rel:g} x mean diag: TD residual / var(G) {res:.3f}")
    del half

    # -- each critic's projected action gradient M = mean dQ/da obs^T ---------------------------------
    s = obs[:steps].double().numpy()
    ob = obs[:steps].reshape(-1, OBS_DIM)
    mu = actor(ob).detach().requires_grad_(True)
    pa = pasts[:steps].reshape(-1, HISTORY * N_ACT)
    f_mu = features(critic, ob, mu, pa).double()            # (N, 1001), differentiable in mu

    def projected(wv):
        dq, = torch.autograd.grad((f_mu @ wv).sum(), mu, retain_graph=True)
        return np.einsum("nba,nbs->as", dq.double().numpy().reshape(steps, rows, N_ACT), s)

    with torch.no_grad():
        q_net = critic(ob, mu, pa)
    f_check = float((f_mu.detach() @ w_trained - q_net[:, 0].double()).abs().max())
    assert f_check < 1e-3 * float(q_net.abs().max()) + 1e-4, f"features do not reproduce the critic: {f_check}"

    # the exact gamma action gradient along the same trajectory, and the true descent
    yarr = np.stack(ys)
    h = closed_loop_impulse(jac, w, K)
    g_exact = np.zeros((steps, rows, N_ACT))
    for k in range(K):
        g_exact += gamma ** k * np.einsum("oa,nbo->nba", h[k], yarr[k:k + steps])
    m_exact = -2.0 * np.einsum("nba,nbs->as", g_exact, s)
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "rl10"))
    from horizon_gradient import setup  # noqa: E402
    torch.set_default_dtype(torch.float64)
    f, phi_x = setup(w)
    fw = np.linspace(0.0, FS / 2, 4001)
    wn = torch.full((len(fw),), white_v ** 2 / len(fw))
    j = torch.from_numpy(jac).clone().requires_grad_(True)
    cost = sensor_power(j, *responses(w, f), phi_x).sum()
    if white_v > 0:
        gw, _, zw = responses(w, fw)
        cost = cost + sensor_power(j, gw, gw, zw, wn).sum()
    true_desc = -torch.autograd.grad(cost, j)[0].numpy()
    torch.set_default_dtype(torch.float32)
    grads = pole_gradients(jac, w, 0.99)

    def cos(x, z):
        return float((x * z).sum() / np.sqrt((x * x).sum() * (z * z).sum()))

    table = [("learned critic (as trained)", projected(w_trained))]
    for lam_rel in (1e-6, 1e-3):
        for name in ("all rows", "rows 1-half", "rows 2nd half"):
            table.append((f"LSTD head, ridge {lam_rel:g}, {name}", projected(fits[(lam_rel, name)])))
    table.append((f"exact gamma {gamma} along the trajectory", m_exact))
    print(f"{'direction':<44} {'cos true descent':>17} {'cos exact':>10}   d|pole|/d(step) x1e3 per pole above 0.99")
    for name, d in table:
        u = d / np.linalg.norm(d)
        rates = " ".join(f"{1e3 * float((gr * u).sum()):+7.2f}" for gr in grads)
        print(f"{name:<44} {cos(d, true_desc):+17.3f} {cos(d, m_exact):+10.3f}   {rates}")
    print(f"true descent                                 {'':>17} {cos(true_desc, m_exact):+10.3f}   "
          + " ".join(f"{1e3 * float((gr * true_desc / np.linalg.norm(true_desc)).sum()):+7.2f}" for gr in grads))


if __name__ == "__main__":
    if "--extend" in sys.argv:
        sys.argv.remove("--extend")
        EXTEND = True
    main(sys.argv[1], *(int(a) for a in sys.argv[2:4]))
