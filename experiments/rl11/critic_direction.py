"""Where a trained DDPG critic tells its actor to go, against an exact critic, in the closed loop on `fir`.

`experiments/rl10/horizon_gradient.py` gives the direction in which an *exact* Q_gamma critic moves a
linear actor's gain J (4, 200). This script measures the *learned* critic of a training checkpoint
at the same actor:

1. It runs the checkpoint's actor in the loop on `fir` as the training did: the training exciter
   (`noise`), the actor's drives plus white exploration noise of the run's `explore_white_v` V RMS,
   ROWS rows for STEPS samples after a warm-up of WARM samples (the loop's slow poles fill in).
2. At every visited state it takes the critic's action gradient at a = actor(obs) (what DDPG's actor
   loss differentiates) and projects it on a linear actor: M_critic = mean dQ/da obs^T (4, 200).
3. The same projection of the exact closed-loop action gradient along the same trajectory:
   dQ_gamma/da_n = -2 sum_k gamma^k H_k^T y(n + k), H_k the response of the sensors k steps after a
   unit drive with the linearised actor reacting (``closed_loop_impulse``), truncated at K samples.
4. The frequency-domain exact direction of horizon_gradient.py (stationary loop, same noise), as a check
   of 3.

For each it prints the cosine with the true descent direction of the steady-state cost (gamma = 1,
drive noise counted) and how a unit step along it moves each loop pole above 0.99 (x 1e3, > 0
outwards). The learned critic's figures carry its sampling error: the two halves of the rows are
printed separately.

With ``--linear`` the loop runs the actor's linearisation u = J obs instead of the actor itself, and
the critic is asked at a = J obs: the trajectory is then that of the linear loop the frequency-domain
references describe, so a gap between the along-trajectory and the stationary references is not the
actor's nonlinearity.

    .venv/bin/python experiments/rl11/critic_direction.py [--linear] CKPT [ROWS] [STEPS]
"""
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "rl10"))
from exact_descent import FS, pole_gradients, radius, responses, sensor_power  # noqa: E402
from horizon_gradient import dpg_gradient, setup  # noqa: E402

from agents import ddpg  # noqa: E402
from agents.rl_common import HISTORY, N_ACT, OBS_DIM, config_from_dict, linear_loop_matrix, load_checkpoint, resolve_reward_scale  # noqa: E402
from plants.envs import make_env  # noqa: E402
from plants.registry import design_model_weights  # noqa: E402

WARM = 3000
K = 1500


def closed_loop_impulse(jac: np.ndarray, w: np.ndarray, n: int) -> np.ndarray:
    """(n, 4 sensors, 4 drives) H_k: sensors k samples after a unit extra drive at step 0, with the
    linear actor u = J obs reacting (the loop of ``linear_loop_matrix``)."""
    a = linear_loop_matrix(jac, w)
    b = np.zeros((a.shape[0], N_ACT))
    b[:4] = w[:, 1:, 0]                      # y(0) += G_0 du
    b[OBS_DIM:OBS_DIM + 4] = np.eye(4)       # the applied drive enters the drive history
    out = np.empty((n, 4, N_ACT))
    x = b
    for k in range(n):
        out[k] = x[:4]
        x = a @ x
    return out


def held_impulse(jac: np.ndarray, w: np.ndarray, hold: int, n: int) -> np.ndarray:
    """(n, 4, 4) as ``closed_loop_impulse``, but the drives of the ``hold`` - 1 steps after the
    perturbed one do not react to it (the n-step target, n = ``hold``, of a replay whose behaviour
    policy did not respond): open-loop paths G_k up to k = hold - 1, then the loop from the perturbed
    state."""
    a = linear_loop_matrix(jac, w)
    g = w[:, 1:, :]
    n_lag = g.shape[2]
    out = np.zeros((n, 4, N_ACT))
    for k in range(min(hold, n)):
        if k < n_lag:
            out[k] = g[:, :, k]
    # loop state at t + hold (before its drive): y(t+hold-1 .. t+hold-50), u(t+hold-1 .. t+hold-49)
    x = np.zeros((a.shape[0], N_ACT))
    for j in range(hold):
        lag = hold - 1 - j                              # slot of y(t + j)
        if lag < OBS_DIM // 4 and j < n_lag:
            x[4 * lag:4 * lag + 4] = g[:, :, j]
    if hold - 1 < n_lag - 1:
        x[OBS_DIM + 4 * (hold - 1): OBS_DIM + 4 * hold] = np.eye(4)    # u(t) still in the drive history
    for k in range(hold, n):
        x = a @ x
        out[k] = x[:4]
    return out


def main(ckpt: str, rows: int = 64, steps: int = 4000, linear: bool = False) -> None:
    torch.set_default_dtype(torch.float32)
    payload = load_checkpoint(ckpt, "ddpg")
    cfg = config_from_dict(ddpg.DDPGConfig, payload["config"])
    parts = ddpg.make_agent(cfg)
    parts["loss"].load_state_dict(payload["state"]["loss"])
    loss = parts["loss"]
    actor, critic = parts["actor"], parts["critic"]
    loss.actor_network_params.to_module(loss.actor_network)      # the trained weights into the modules
    loss.value_network_params.to_module(loss.value_network)
    gamma, white_v = float(cfg.gamma), float(cfg.explore_white_v)
    w = design_model_weights("fir")
    jac = torch.autograd.functional.jacobian(lambda o: actor(o), torch.zeros(OBS_DIM)).double().numpy()
    r, fr = radius(jac, w)
    print(f"{ckpt}: gamma {gamma}, explore_white_v {white_v} V; |J| {np.linalg.norm(jac):.3f}, "
          f"radius {r:.4f} at {fr:.1f} Hz" + ("; the loop runs the linearised actor u = J obs" if linear else ""))
    if linear:
        jac_t = torch.from_numpy(jac).float()

        def act(o):
            return o @ jac_t.T
    else:
        act = actor

    # -- 1-2: the loop as trained, and the learned critic's direction ---------------------------
    env = make_env("fir", batch_size=rows, scenario="noise", seed=4242, max_steps=10**9)
    gen = torch.Generator().manual_seed(4243)
    td = env.reset()
    past = torch.zeros(rows, HISTORY * N_ACT)
    obs_l, past_l, ys = [], [], []
    with torch.no_grad():
        for n in range(WARM + steps + K):
            o = td.get("observation")
            u = (act(o) + white_v * torch.randn(rows, N_ACT, generator=gen)).clamp(-2.0, 2.0)
            td.set("action", u)
            out, td = env.step_and_maybe_reset(td)
            if WARM <= n < WARM + steps:
                obs_l.append(o.clone())
                past_l.append(past.clone())
            if n >= WARM:
                ys.append(out.get(("next", "observation"))[:, :N_ACT].double().numpy())
            past = torch.cat([u, past[:, :-N_ACT]], 1)
    obs = torch.stack(obs_l)                                     # (T, B, 200)
    pasts = torch.stack(past_l)
    # the actor's gain where the loop runs, against its small-signal gain (what the shield checks)
    pick = torch.randperm(steps * rows, generator=torch.Generator().manual_seed(4244))[:256]
    x = obs.reshape(-1, OBS_DIM)[pick]
    jac_v = torch.autograd.functional.jacobian(lambda o: actor(o).mean(0), x).sum(1).double().numpy()
    rv, frv = radius(jac_v, w)
    print(f"actor's mean Jacobian at 256 visited observations: |J| {np.linalg.norm(jac_v):.3f} (at 0: "
          f"{np.linalg.norm(jac):.3f}), cos with J(0) {float((jac_v * jac).sum()) / np.linalg.norm(jac_v) / np.linalg.norm(jac):+.3f}; "
          f"its loop's radius {rv:.4f} at {frv:.1f} Hz")
    a = act(obs.reshape(-1, OBS_DIM)).detach().requires_grad_(True)
    extra = [pasts.reshape(-1, HISTORY * N_ACT)] if cfg.critic_past_actions else []
    q = critic(obs.reshape(-1, OBS_DIM), a, *extra)
    dq, = torch.autograd.grad(q.sum(), a)
    dq = dq.double().numpy().reshape(steps, rows, N_ACT)
    s = obs.double().numpy()
    halves = [slice(0, rows // 2), slice(rows // 2, rows)]
    m_critic = [np.einsum("nba,nbs->as", dq[:, h], s[:, h]) for h in halves]

    # -- 3: the exact closed-loop action gradient along the same trajectory ----------------------
    y = np.stack(ys)                                             # (steps + K, B, 4)
    h = closed_loop_impulse(jac, w, K)
    g_exact = np.zeros((steps, rows, N_ACT))
    for k in range(K):
        g_exact += gamma ** k * np.einsum("oa,nbo->nba", h[k], y[k:k + steps])
    g_exact *= -2.0
    m_exact = [np.einsum("nba,nbs->as", g_exact[:, h_], s[:, h_]) for h_ in halves]
    hold = int(cfg.n_step)
    h_held = held_impulse(jac, w, hold, K)
    assert np.allclose(held_impulse(jac, w, 1, 60), h[:60])
    g_held = np.zeros((steps, rows, N_ACT))
    for k in range(K):
        g_held += gamma ** k * np.einsum("oa,nbo->nba", h_held[k], y[k:k + steps])
    m_held = -2.0 * np.einsum("nba,nbs->as", g_held, s)

    # -- 4: the frequency-domain references --------------------------------------------------------
    torch.set_default_dtype(torch.float64)
    f, phi = setup(w)
    fw = np.linspace(0.0, FS / 2, 4001)
    wn = torch.full((len(fw),), white_v ** 2 / len(fw))
    jt = torch.from_numpy(jac)

    def freq_dir(gm):
        d = dpg_gradient(jt, w, f, phi, gm)
        if white_v > 0:
            d = d + dpg_gradient(jt, w, fw, wn, gm, drive=True)
        return d.numpy()

    j = jt.clone().requires_grad_(True)
    cost = sensor_power(j, *responses(w, f), phi).sum()
    if white_v > 0:
        gw, _, zw = responses(w, fw)
        cost = cost + sensor_power(j, gw, gw, zw, wn).sum()
    true_desc = -torch.autograd.grad(cost, j)[0].numpy()

    ev = np.linalg.eigvals(linear_loop_matrix(jac, w))
    poles = sorted({(round(float(abs(e)), 4), round(float(abs(np.angle(e))) * FS / (2 * np.pi), 1))
                    for e in ev if abs(e) > 0.99}, reverse=True)
    grads = pole_gradients(jac, w, 0.99)

    def cos(x, z):
        return float((x * z).sum() / np.sqrt((x * x).sum() * (z * z).sum()))

    print(f"poles > 0.99: {poles}")
    print(f"{'direction':<44} {'cos with true descent':>22}   d|pole|/d(step) x1e3 per pole above")
    table = [(f"learned critic, rows 1-{rows // 2}", m_critic[0]), (f"learned critic, rows {rows // 2 + 1}-{rows}", m_critic[1]),
             (f"exact gamma {gamma} along the trajectory, 1st half", m_exact[0]),
             (f"exact gamma {gamma} along the trajectory, 2nd half", m_exact[1]),
             (f"exact gamma {gamma}, stationary (frequency domain)", freq_dir(gamma)),
             (f"gamma {gamma}, drives held {hold - 1} steps (n-step)", m_held),
             ("exact gamma 1, stationary", freq_dir(1.0))]
    for name, d in table:
        u = d / np.linalg.norm(d)
        rates = " ".join(f"{1e3 * float((gr * u).sum()):+7.2f}" for gr in grads)
        print(f"{name:<44} {cos(d, true_desc):+22.3f}   {rates}")
    mc = m_critic[0] + m_critic[1]
    me = m_exact[0] + m_exact[1]
    print(f"learned vs exact-gamma along the trajectory: cos {cos(mc, me):+.3f}, "
          f"norm ratio {np.linalg.norm(mc) / np.linalg.norm(me):.3g} (the critic's reward is scaled)")
    print(f"learned vs drives held {hold - 1} steps: cos {cos(mc, m_held):+.3f}")

    # -- a critic linear in the action, fitted where the replay's actions were ----------------------
    # such a critic's gradient is the one at the replay's actions mu_b(s), not at mu(s): with
    # mu_b = c mu, the exact gradient there is the one at mu plus 2 R (1 - c) mu(s) (R the curvature)
    r_sum = np.einsum("k,koa,kob->ab", gamma ** np.arange(K), h, h)
    mu_obs = np.einsum("nba,nbs->as", act(obs.reshape(-1, OBS_DIM)).detach().double().numpy()
                       .reshape(steps, rows, N_ACT), s)
    print("learned vs the exact gradient at the actions c x mu(s) (a critic with no curvature in a, "
          "fitted on an older, weaker actor's actions):")
    print("   " + "  ".join(f"c {c:.2f}: {cos(mc, me + 2 * (1 - c) * r_sum @ mu_obs):+.3f}"
                           for c in (1.0, 0.75, 0.5, 0.25, 0.0)))
    fd = freq_dir(gamma)
    print("   the same with the stationary exact gradient (no sampling error in the reference):")
    print("   " + "  ".join(f"c {c:.2f}: {cos(mc, fd + 2 * (1 - c) * r_sum @ mu_obs / (steps * rows)):+.3f}"
                           for c in (1.0, 0.75, 0.5, 0.25, 0.0)))
    for c in (0.5, 0.0):
        d = fd + 2 * (1 - c) * r_sum @ mu_obs / (steps * rows)
        print(f"   c {c:.2f}: cos with true descent {cos(d, true_desc):+.3f}; d|pole| x1e3 "
              + " ".join(f"{1e3 * float((gr * d / np.linalg.norm(d)).sum()):+7.2f}" for gr in grads))

    # -- the critic's curvature in the action against the exact one ------------------------------
    scale = resolve_reward_scale(cfg)
    ids = torch.randperm(obs.shape[0] * rows, generator=gen)[:256]
    o2, p2 = obs.reshape(-1, OBS_DIM)[ids], pasts.reshape(-1, HISTORY * N_ACT)[ids]
    hess = np.zeros((N_ACT, N_ACT))
    for i in range(len(ids)):
        def q_of(a_):
            return critic(o2[i], a_, *([p2[i]] if cfg.critic_past_actions else [])).squeeze()
        hess += torch.autograd.functional.hessian(q_of, act(o2[i]).detach()).double().numpy() / len(ids)
    r_exact = -2.0 * scale * np.einsum("k,koa,kob->ab", gamma ** np.arange(K), h, h)
    print(f"reward scale {scale:.4g}; the learned gradient's size / the exact one's x scale: "
          f"{np.linalg.norm(mc) / (scale * np.linalg.norm(me)):.3g}")
    print("d2Q/da2 eigenvalues, learned (mean of 256 states):", np.round(np.linalg.eigvalsh(hess), 3).tolist())
    print("d2Q/da2 eigenvalues, exact (-2 scale sum_k gamma^k H_k^T H_k):", np.round(np.linalg.eigvalsh(r_exact), 3).tolist())


if __name__ == "__main__":
    args = sys.argv[1:]
    lin = args[:1] == ["--linear"]
    args = args[1:] if lin else args
    main(args[0], *(int(v) for v in args[1:3]), linear=lin)
