"""DDPG with periodic critic-only phases: after the critic's warm-up, the actor takes CP_ACTOR steps,
then holds still for CP_CRITIC updates while the critic trains on as before (the replay keeps filling
with the held actor's loop), and so on. The untried item "periodic critic-only phases" of
agents/policies/README.md, "What to try next": a critic refitted at a checkpoint on the current loop
is right there (sessions 12 and 15), so a critic given time to catch up after every stretch of actor
steps might stay right along the run, at gamma 0.999 where the exact critic's path follows gamma 1's.

This script runs ``avcbench train ddpg ...`` unchanged, with one hook added from outside (agents/ is not
modified): the actor optimiser's ``step`` is skipped for the critic-only part of each cycle of
CP_ACTOR + CP_CRITIC actor-step calls (counted from the end of the warm-up). The actor's loss is still
computed and back-propagated at those updates, and the shield still checks the (unchanged) loop.

    CP_ACTOR=100 CP_CRITIC=300 .venv/bin/python experiments/rl26/critic_phases.py train ddpg --plant fir ...
"""
import os
import sys

from agents import ddpg

CP_ACTOR = int(float(os.environ.get("CP_ACTOR", "100")))
CP_CRITIC = int(float(os.environ.get("CP_CRITIC", "300")))
_make_agent = ddpg.make_agent


def make_agent(cfg, init_state=None):
    a = _make_agent(cfg, init_state)
    opt, step, calls = a["opt_actor"], a["opt_actor"].step, [0]

    def phased_step(*args, **kw):
        k = calls[0]
        calls[0] += 1
        if k % (CP_ACTOR + CP_CRITIC) >= CP_ACTOR:     # the critic-only part of the cycle
            return None
        return step(*args, **kw)

    opt.step = phased_step
    return a


ddpg.make_agent = make_agent

if __name__ == "__main__":
    from bench.cli import main

    print(f"[phases] the actor steps {CP_ACTOR} times, then holds for {CP_CRITIC} critic updates", file=sys.stderr)
    main(sys.argv[1:])
