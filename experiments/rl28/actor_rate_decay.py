"""DDPG with an actor learning rate that falls once the run is past its fast phase: the open item
"a learning rate that falls once the loop is near its optimum" of agents/policies/README.md ("What to
try next"), since every internal-model seed at ``lr_actor`` 1e-6 (session 27) fell after its best.

This script runs ``avcbench train ddpg ...`` unchanged, with one hook added from outside (agents/ is not
modified): before each actor-optimiser ``step`` the rate is set by a fixed schedule in plant-steps,
``lr_actor`` until DECAY_FROM, then falling linearly to ``lr_actor`` x DECAY_FACTOR at DECAY_TO, and held
there. The schedule does not look at any evaluation. Plant-steps are counted from the actor's steps:
``updates_per_step`` updates follow each env step of ``num_envs`` rows from ``learning_starts`` on, and the
actor steps every ``actor_every`` updates after the critic's warm-up. The count starts at 0 in each
process, so the schedule is for whole runs, not for ``--resume``. Every 2,000 actor steps one line on
stderr gives the count, the plant-steps it stands for, and the rate.

    DECAY_FROM=600000 DECAY_TO=1200000 DECAY_FACTOR=0.1 .venv/bin/python experiments/rl28/actor_rate_decay.py \
        train ddpg --plant fir ...
"""
import os
import sys

from agents import ddpg

DECAY_FROM = float(os.environ.get("DECAY_FROM", "600000"))
DECAY_TO = float(os.environ.get("DECAY_TO", "1200000"))
DECAY_FACTOR = float(os.environ.get("DECAY_FACTOR", "0.1"))
_make_agent = ddpg.make_agent


def rate_factor(plant_steps: float) -> float:
    """The schedule: 1 before DECAY_FROM, DECAY_FACTOR from DECAY_TO on, linear in between."""
    if plant_steps <= DECAY_FROM:
        return 1.0
    if plant_steps >= DECAY_TO:
        return DECAY_FACTOR
    return 1.0 + (DECAY_FACTOR - 1.0) * (plant_steps - DECAY_FROM) / (DECAY_TO - DECAY_FROM)


def make_agent(cfg, init_state=None):
    a = _make_agent(cfg, init_state)
    opt, step, calls = a["opt_actor"], a["opt_actor"].step, [0]
    every, per_step = max(1, int(cfg.actor_every)), max(1, int(cfg.updates_per_step))
    last = [1.0]

    def scheduled_step(*args, **kw):
        calls[0] += 1
        updates = cfg.critic_warmup_updates + every * calls[0]
        plant_steps = cfg.learning_starts + cfg.num_envs * updates / per_step
        f = rate_factor(plant_steps)
        for g in opt.param_groups:      # relative, so that a shield's halving of the rate is kept
            g["lr"] *= f / last[0]
        last[0] = f
        if calls[0] % 2000 == 0:
            print(f"[decay] actor step {calls[0]}: ~{plant_steps:.0f} "
                  f"plant-steps, rate x{f:.3g} ({opt.param_groups[0]['lr']:.3g})", file=sys.stderr)
        return step(*args, **kw)

    opt.step = scheduled_step
    return a


ddpg.make_agent = make_agent

if __name__ == "__main__":
    from bench.cli import main

    print(f"[decay] lr_actor x1 to {DECAY_FROM:.0f} plant-steps, then linearly to x{DECAY_FACTOR} at "
          f"{DECAY_TO:.0f}, held after", file=sys.stderr)
    main(sys.argv[1:])
