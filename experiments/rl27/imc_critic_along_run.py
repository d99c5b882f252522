"""How right a DDPG critic on the internal-model observation is along its own training run.

agents/policies/README.md ("The internal-model observation does not rescue it"): DDPG with
``observe=disturbance`` goes uphill in every run, although its critic is accurate before the actor moves
(cos 0.94). "What to try next" asks for the check along the run, and names a candidate: on the open
loop every drive's effect lasts the 50 taps, and a critic fitted to the replay's older, weaker actors
might credit each drive with cancelling all the vibration it sees ahead (an overshoot).

On ``fir`` with d^ from ``fir``'s own taps the loop is open: the observation is the exciter's vibration
whatever the drives, so a drive change du at step n moves the sensors by G_k du at n + k and nothing
else (the actor's later drives see the same d^). The exact action gradient of the discounted return
along any trajectory is then ``rl_common.exact_action_gradient`` (-2 sum_k gamma^k G_k^T y(n + k)),
times the run's reward scale (the leave-one-out reward has row i's gradient).

For each checkpoint (``experiments/rl27/snapshots.py`` keeps them), this script runs the checkpoint's
actor in its training loop (``make_train_env``, the observer, the run's white drive noise; ROWS rows,
WARM samples of warm-up, then STEPS recorded) and prints, at the visited states:
- ``cos(sample)``: the cosine over all samples of the critic's dQ/da at the drives applied with the exact one;
- ``cos(actor)``: the cosine of the two gradients at a = actor(obs) and at the drives applied, projected
  on a linear actor (mean dQ/da obs^T, (4, 200)): the direction DDPG moves the actor's gain in;
- ``cos(descent)``: the same projection of the critic against the exact gamma = 1 gradient (the true
  descent of the mean-square vibration); ``ratio``: RMS of the critic's projection over the exact one's
  (> 1: the critic asks for more than the true return gains);
- the actor's loop: the mean squared sensors over the uncontrolled run's, with the same exciter;
- ``step``: from the second checkpoint on, the cosine of the actor's actual move since the checkpoint
  before (the change of its gain J = d actor / d obs at obs = 0) with the exact descent direction and with
  the critic's direction measured at that checkpoint before (Adam and the network stand between them).
With NPZ=path the projections and gains are also written there.

    .venv/bin/python experiments/rl27/imc_critic_along_run.py runs/rl27/imc3e-6.at*.ckpt
"""
import os
import re
import sys

import numpy as np
import torch

from agents import ddpg
from agents.rl_common import (N_ACT, Collect, config_from_dict, exact_action_gradient, load_checkpoint,
                              make_observer, make_train_env)
from plants.registry import make_plant

ROWS = int(os.environ.get("ROWS", "64"))
WARM = int(os.environ.get("WARM", "1000"))
STEPS = int(os.environ.get("STEPS", "2000"))


def cos(a, b) -> float:
    a, b = np.ravel(a), np.ravel(b)
    return float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b) + 1e-300))


def run_loop(cfg, actor, white_v: float, controlled: bool, seed: int = 4242):
    env = make_train_env(cfg)
    env.set_seed(seed)
    observer = make_observer(cfg, actor)
    ys: list = []
    push = observer.push

    def recording_push(y, u):
        ys.append(np.array(y, dtype=np.float64))
        return push(y, u)

    observer.push = recording_push
    col = Collect(env, past_actions=True, observer=observer)
    col.start()
    gen = torch.Generator().manual_seed(seed + 1)
    obs_l, past_l, act_l = [], [], []
    m = make_plant("fir").weights.shape[-1]
    with torch.no_grad():
        for n in range(WARM + STEPS + m):
            o = col.td.get("observation")
            u = actor(o) if controlled else torch.zeros(ROWS, N_ACT)
            u = (u + white_v * torch.randn(ROWS, N_ACT, generator=gen)).clamp(-2.0, 2.0)
            if WARM <= n < WARM + STEPS:
                obs_l.append(o.clone())
                past_l.append(col.past.clone())
                act_l.append(u.clone())
            col.step(u)
    y = np.stack(ys)[WARM:]                                  # (STEPS + m, B, 4): y(n) answering u(n)
    return torch.stack(obs_l), torch.stack(past_l), torch.stack(act_l), y


def main(paths) -> None:
    torch.set_num_threads(1)
    w = make_plant("fir").weights
    base = None
    prev = None
    saved: dict = {}
    for path in sorted(paths, key=lambda p: int(re.search(r"\.at(\d+)\.ckpt$", p).group(1)) if ".at" in p else 1 << 60):
        payload = load_checkpoint(path, "ddpg")
        cfg = config_from_dict(ddpg.DDPGConfig, payload["config"])
        cfg.num_envs, cfg.threads = ROWS, 1
        a = ddpg.make_agent(cfg)
        a["loss"].load_state_dict(payload["state"]["loss"])
        a["loss"].actor_network_params.to_module(a["loss"].actor_network)
        a["loss"].value_network_params.to_module(a["loss"].value_network)
        actor, critic = a["actor"], a["critic"]
        scale, gamma, white_v = float(payload["extra"]["reward_scale"]), float(cfg.gamma), float(cfg.explore_white_v)
        if base is None:
            base = float(np.mean(run_loop(cfg, actor, white_v, controlled=False)[3][:STEPS] ** 2))
        obs, past, act, y = run_loop(cfg, actor, white_v, controlled=True)
        t = STEPS
        g_ex = exact_action_gradient(w, y, gamma)[:t] * scale           # (T, B, 4)
        g_1 = exact_action_gradient(w, y, 1.0)[:t] * scale

        def critic_grad(action):
            x = action.clone().requires_grad_(True)
            q = critic(obs.reshape(-1, obs.shape[-1]), x.reshape(-1, N_ACT), past.reshape(-1, past.shape[-1]))
            (g,) = torch.autograd.grad(q.sum(), x)
            return g.double().numpy()

        with torch.no_grad():
            pi = actor(obs.reshape(-1, obs.shape[-1])).reshape(act.shape)
        g_c_beh = critic_grad(act)
        g_c_pi = critic_grad(pi)
        o = obs.double().numpy()

        def proj(g):
            return np.einsum("tba,tbo->ao", g, o) / (o.shape[0] * o.shape[1])

        m_c, m_ex, m_1 = proj(g_c_pi), proj(g_ex), proj(g_1)
        steps = int(payload["extra"]["steps"])
        ratio = np.linalg.norm(m_c) / np.linalg.norm(m_ex)
        jac = torch.autograd.functional.jacobian(actor, torch.zeros(obs.shape[-1])).double().numpy()
        step = "" if prev is None else (f"; step: cos(dJ, descent before) {cos(jac - prev[0], prev[2]):+.3f}, "
                                        f"cos(dJ, critic before) {cos(jac - prev[0], prev[1]):+.3f}")
        prev = (jac, m_c, m_1)
        saved[str(steps)] = np.stack([jac, m_c, m_ex, m_1])
        print(f"{steps:>8d} plant-steps: loop {float(np.mean(y[:t] ** 2)) / base:.3f} of uncontrolled; "
              f"|J| {np.linalg.norm(jac):.3f}; "
              f"cos(sample) {cos(g_c_beh, g_ex):+.3f}; cos(actor) {cos(m_c, m_ex):+.3f}; "
              f"cos(descent) {cos(m_c, m_1):+.3f}; cos(exact gamma, descent) {cos(m_ex, m_1):+.3f}; ratio {ratio:.2f}; "
              f"per actuator cos(actor) {', '.join(f'{cos(m_c[k], m_ex[k]):+.2f}' for k in range(N_ACT))}" + step,
              flush=True)
    if os.environ.get("NPZ"):
        np.savez(os.environ["NPZ"], **saved)


if __name__ == "__main__":
    main(sys.argv[1:])
