"""DDPG with its critic's linear head re-solved by LSTD-Q inside the training loop (LS-DQN's shallow
update, Levine et al. 2017), every EVERY plant-steps on the last SAMPLES transitions of the loop.

Session 23 (agents/policies/README.md, "An LSTD-Q fit of the critic's linear head") found that one
LSTD-Q solve at a checkpoint at the bound turns the critic's action gradient from cos -0.15 to +0.76
with the true descent, where the SGD-trained critic points the wrong way. Not measured there: the
same solve repeated inside the training loop, so that the head follows the actor. This script runs
``avcbench train ddpg ...`` unchanged, with two hooks added from outside (agents/ is not modified):
the replay buffer also keeps the raw (B, n_step) chunks the loop stores, and every EVERY plant-steps
the head [last layer on the last hidden layer's 200 units, its bias, the bilinear head a^T W obs]
of the online and the target critic is replaced by the LSTD-Q solution

    (sum phi_t (phi_t - gamma^n phi'_t)^T + lam I) w = sum phi_t G_t,  G_t = sum_{k<n} gamma^k r_{t+k},
    phi_t = features(obs_t, a_t, past_t),  phi'_t = features(obs_{t+n}, mu(obs_{t+n}), past_{t+n})

with the run's gamma, n_step, scaled (leave-one-out) reward and the online critic's hidden layers;
lam = RIDGE x mean diagonal of Phi^T Phi. The hidden layers keep training by SGD as before; with
LSTD_FREEZE=1 the head is LSTD's alone after the first refit (SGD no longer moves it).

    LSTD_EVERY=25000 LSTD_SAMPLES=65536 LSTD_RIDGE=1e-4 \
      .venv/bin/python experiments/rl25/lstd_refit.py train ddpg --plant fir ... (avcbench train's arguments)
"""
import os
import sys
import time

import torch

from agents import ddpg
from agents import rl_common as C

EVERY = int(float(os.environ.get("LSTD_EVERY", "25000")))
SAMPLES = int(float(os.environ.get("LSTD_SAMPLES", "65536")))
RIDGE = float(os.environ.get("LSTD_RIDGE", "1e-4"))
START = int(float(os.environ.get("LSTD_START", "0")))   # first refit at or after this many plant-steps
FREEZE = os.environ.get("LSTD_FREEZE", "0") == "1"      # after the first refit, SGD no longer moves the head
STATE: dict = {}


def features(critic, obs, act, past):
    """[last hidden layer (200), 1, a (x) obs (800)] (N, 1001): Q's linear-in-parameters part."""
    o, a = obs * critic.obs_scale, act / critic.action_scale_v
    hidden = critic.net[:-1](torch.cat([o, a, past / critic.action_scale_v], -1))
    hs = critic.head_scale
    bil = ((a * hs)[:, :, None] * (o * hs)[:, None, :]).reshape(len(obs), -1)
    return torch.cat([hidden, torch.ones(len(obs), 1), bil], -1)


def head_keys(params):
    """The (last layer weight, bias, bilinear weight) entries of a critic's parameter TensorDict."""
    flat = params.flatten_keys(".")
    last = max(int(k.split(".")[-2]) for k in flat.keys() if ".net." in f".{k}" and k.endswith("weight"))
    keys = [k for k in flat.keys() if k.endswith(f"net.{last}.weight")] + \
           [k for k in flat.keys() if k.endswith(f"net.{last}.bias")] + \
           [k for k in flat.keys() if k.endswith("bilinear.weight")]
    assert len(keys) == 3, keys
    return flat, keys


def refit(steps: int) -> None:
    a, cfg, chunks = STATE["agent"], STATE["cfg"], STATE["chunks"]
    loss, critic, actor = a["loss"], a["critic"], a["actor"]
    n, gamma = int(cfg.n_step), float(cfg.gamma)
    t0 = time.perf_counter()
    obs = torch.cat([c["observation"] for c in chunks], 1)            # (B, T, 200)
    act = torch.cat([c["action"] for c in chunks], 1)
    past = torch.cat([c["past_actions"] for c in chunks], 1)
    rew = torch.cat([c["next", "reward"] for c in chunks], 1)[..., 0].double()   # (B, T)
    b, t_all = rew.shape
    t_fit = t_all - n
    disc = gamma ** torch.arange(n, dtype=torch.float64)
    g = sum(disc[k] * rew[:, k:k + t_fit] for k in range(n)).reshape(-1)
    with loss.value_network_params.to_module(loss.value_network), torch.no_grad():
        ob = obs[:, :t_fit].reshape(-1, C.OBS_DIM)
        phi = features(critic, ob, act[:, :t_fit].reshape(-1, C.N_ACT), past[:, :t_fit].reshape(-1, past.shape[-1]))
        o2 = obs[:, n:].reshape(-1, C.OBS_DIM)
        phi2 = features(critic, o2, actor(o2), past[:, n:].reshape(-1, past.shape[-1]))
    d = phi - gamma ** n * phi2
    a_mat = (phi.T @ d).double()   # float32 products (the Gram's cost), solved in float64
    lam = RIDGE * float((phi * phi).sum()) / phi.shape[1]
    phi, d = phi.double(), d.double()
    w = torch.linalg.solve(a_mat + lam * torch.eye(phi.shape[1], dtype=torch.float64), phi.T @ g)
    flat, keys = head_keys(loss.value_network_params)
    w_old = torch.cat([flat[k].detach().reshape(-1) for k in keys]).double()
    res_old = float((d @ w_old - g).pow(2).mean() / g.var())
    res_new = float((d @ w - g).pow(2).mean() / g.var())
    for params in (loss.value_network_params, loss.target_value_network_params):
        fl, ks = head_keys(params)
        i = 0
        for k in ks:
            p = fl[k]
            p.data.copy_(w[i:i + p.numel()].reshape(p.shape).to(p.dtype))
            i += p.numel()
    if FREEZE:   # a frozen parameter takes no gradient, and Adam skips it
        for params in (loss.value_network_params,):
            fl, ks = head_keys(params)
            for k in ks:
                fl[k].requires_grad_(False)
    STATE["refits"] += 1
    print(f"[lstd] {steps} plant-steps: refit {STATE['refits']} on {b} x {t_fit} samples, TD residual / var(G) "
          f"{res_old:.3f} -> {res_new:.3f}, |w| {w_old.norm():.3g} -> {w.norm():.3g} "
          f"({time.perf_counter() - t0:.1f} s)", file=sys.stderr, flush=True)


class Recording:
    """The replay buffer, plus a ring of the last raw chunks and the refit trigger."""

    def __init__(self, rb):
        self.rb = rb
        self.steps = 0

    def extend(self, data):
        self.rb.extend(data)
        chunks, cfg = STATE["chunks"], STATE["cfg"]
        chunks.append(data.select("observation", "action", "past_actions", ("next", "reward")).clone())
        b = data.shape[0]
        while sum(c.shape[1] for c in chunks[1:]) * b >= SAMPLES + cfg.n_step * b:
            chunks.pop(0)
        self.steps += data.numel()
        warm_steps = cfg.learning_starts + cfg.critic_warmup_updates * cfg.num_envs // max(cfg.updates_per_step, 1)
        if self.steps >= max(START, warm_steps) and self.steps >= STATE["next"]:
            while STATE["next"] <= self.steps:
                STATE["next"] += EVERY
            refit(self.steps)

    def __getattr__(self, name):
        return getattr(self.rb, name)

    def __len__(self):
        return len(self.rb)


_make_rb, _make_agent = C.make_replay_buffer, ddpg.make_agent


def make_replay_buffer(*args, **kw):
    return Recording(_make_rb(*args, **kw))


def make_agent(cfg, init_state=None):
    if not (cfg.critic_bilinear and cfg.critic_past_actions) or cfg.critic_concave or cfg.critic_quadratic:
        raise SystemExit("this script refits the bilinear head with past drives (the arm's critic)")
    if cfg.n_step <= 1:
        raise SystemExit("this script needs n_step > 1 (the loop stores (B, n_step) chunks)")
    a = _make_agent(cfg, init_state)
    STATE.update(agent=a, cfg=cfg, chunks=[], next=EVERY, refits=0)
    return a


C.make_replay_buffer = make_replay_buffer
ddpg.make_agent = make_agent

if __name__ == "__main__":
    from bench.cli import main

    print(f"[lstd] head refit every {EVERY} plant-steps on the last {SAMPLES} transitions, ridge {RIDGE:g}"
          + (", head frozen between refits" if FREEZE else ""), file=sys.stderr)
    main(sys.argv[1:])
