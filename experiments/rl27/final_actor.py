"""Write the actor a training checkpoint holds now (its last iterate, not the selected one) as an actor
file, with the observation it was trained on: for runs whose periodic selection plant is not the one
to judge them on (a run trained on ``fir-broadband`` and selected on ``fir``).

    .venv/bin/python experiments/rl27/final_actor.py CKPT OUT.pt
"""
import sys

from agents import ddpg
from agents.mlp import save_actor
from agents.rl_common import config_from_dict, load_checkpoint, make_observer


def main(ckpt: str, out: str) -> None:
    payload = load_checkpoint(ckpt, "ddpg")
    cfg = config_from_dict(ddpg.DDPGConfig, payload["config"])
    a = ddpg.make_agent(cfg)
    a["loss"].load_state_dict(payload["state"]["loss"])
    a["loss"].actor_network_params.to_module(a["loss"].actor_network)
    actor = a["actor"]
    make_observer(cfg, actor)          # marks the observation and its model on the actor
    save_actor(out, actor, "ddpg", {"command": f"experiments/rl27/final_actor.py {ckpt} {out}",
                                    "selected": f"the last iterate, {payload['extra']['steps']} plant-steps",
                                    "config": payload["config"]})


if __name__ == "__main__":
    main(*sys.argv[1:])
