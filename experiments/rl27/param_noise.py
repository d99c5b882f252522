"""DDPG with per-row gain (parameter-space) exploration: the untried item "per-row gain exploration"
of agents/policies/README.md, "What to try next".

Each of the 64 batch rows drives its plant with its own perturbed actor: the output layer's weights
W (4 x 200) plus a per-row perturbation D_r (entries sigma * N(0, 1)), held for PN_HOLD env steps and
then redrawn (Plappert et al. 2018, "Parameter space noise for exploration", restricted to the output
layer: the hidden layers are near-linear at actor_obs_scale=1, so D_r is a per-row change of the
loop's feedback gain). sigma adapts, as in Plappert et al., so that the RMS drive deviation
|pi_r(s) - pi(s)| over the rows is PN_TARGET_V: after every env step sigma is multiplied by 1.01 if the
step's deviation was below the target and divided by 1.01 otherwise (D_r = sigma * E_r, with E_r held). The suite arm's white drive noise is
added on top as before (set explore_white_v=0 to explore by parameters only).

Why: with the arm's common random numbers (all rows share one exciter) and the leave-one-out reward,
the rows differ only by their exploration, so a row's reward against its group's says what its gain
change did. White drive noise is independent of the state; a gain change is not, and it is the
direction in which the loop meets the 48.7 Hz bound (sessions 11-16). The critic's cross terms (the
state-dependent part of dQ/da) are what the learned critics got wrong (session 14).

This script runs ``avcbench train ddpg ...`` unchanged, with the behaviour policy wrapped from outside
(agents/ is not modified). The shield still checks the unperturbed actor's loop; the shipped actor is
the unperturbed one.

With PN_MODE=gain the perturbation is the actor's own drives scaled instead: row r drives
(1 + PN_GAIN * g_rk) pi(s)_k on actuator k, with g_rk ~ N(0, 1) held PN_HOLD env steps (a per-row
change of the loop gain along the actor's own direction, the one that meets the bound).

    PN_TARGET_V=0.05 PN_HOLD=200 .venv/bin/python experiments/rl27/param_noise.py train ddpg --plant fir ...
"""
import os
import sys

import torch

from agents import rl_common

PN_TARGET_V = float(os.environ.get("PN_TARGET_V", "0.05"))
PN_HOLD = int(float(os.environ.get("PN_HOLD", "200")))
PN_SIGMA0 = float(os.environ.get("PN_SIGMA0", "0.01"))
PN_MODE = os.environ.get("PN_MODE", "layer")      # "layer" (above) or "gain" (below)
PN_GAIN = float(os.environ.get("PN_GAIN", "0.2"))
_run = rl_common.run_off_policy


def run_off_policy(agent, cfg, parts, update, out, **kw):
    actor, behaviour = parts["actor"], parts["behaviour"]
    gen = torch.Generator().manual_seed(int(cfg.seed) * 7919 + 27)
    last = actor.net[-1]
    st = {"sigma": PN_SIGMA0, "t": 0, "e": None, "dev2": 0.0, "n": 0, "log": []}

    def redraw():
        if st["n"]:
            dev = (st["dev2"] / st["n"]) ** 0.5
            st["log"].append((st["t"], st["sigma"], dev))
            if len(st["log"]) % 10 == 0:
                print(f"\n[pn] env step {st['t']}: sigma {st['sigma']:.3g}, drive deviation {dev:.4f} V RMS "
                      f"over the last hold (target {PN_TARGET_V})", file=sys.stderr)
        if PN_MODE == "gain":
            st["g"] = torch.randn(cfg.num_envs, last.weight.shape[0], generator=gen)
        else:
            st["e"] = torch.randn(cfg.num_envs, *last.weight.shape, generator=gen)
        st["dev2"], st["n"] = 0.0, 0

    def perturbed(obs):
        if st["t"] % PN_HOLD == 0:
            redraw()
        st["t"] += 1
        if PN_MODE == "gain":       # row r's drives are (1 + PN_GAIN * g_rk) times the actor's, g held
            a = actor(obs)
            dev = PN_GAIN * st["g"] * a
            st["dev2"] += float(dev.pow(2).mean())
            st["n"] += 1
            return (behaviour(obs) + dev).clamp(-2.0, 2.0)
        h = actor.net[:-1](obs * actor.obs_scale)                  # (B, 200) hidden features
        z = last(h)                                                 # (B, 4) the actor's pre-tanh output
        zp = z + st["sigma"] * torch.einsum("bij,bj->bi", st["e"], h)
        dev = (torch.tanh(zp) - torch.tanh(z)) * actor.action_scale_v
        d2 = float(dev.pow(2).mean())
        st["sigma"] *= 1.01 if d2 < PN_TARGET_V ** 2 else 1 / 1.01
        st["dev2"] += d2
        st["n"] += 1
        return (behaviour(obs) + dev).clamp(-2.0, 2.0)

    parts = dict(parts, behaviour=perturbed)
    parts["provenance"] = dict(parts.get("provenance", {}), exploration=(
        (f"experiments/rl27/param_noise.py: per-row output-layer perturbation, target {PN_TARGET_V} V RMS, "
         f"held {PN_HOLD} env steps") if PN_MODE == "layer" else
        f"experiments/rl27/param_noise.py: per-row gain 1 + {PN_GAIN} N(0, 1) per actuator, held {PN_HOLD} env steps"))
    return _run(agent, cfg, parts, update, out, **kw)


rl_common.run_off_policy = run_off_policy

if __name__ == "__main__":
    from bench.cli import main

    print(f"[pn] mode {PN_MODE}: target {PN_TARGET_V} V RMS (layer) or gain {PN_GAIN} (gain), held {PN_HOLD} env steps",
          file=sys.stderr)
    main(sys.argv[1:])
