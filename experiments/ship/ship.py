"""Copy the retrained actors of ``experiments/ship/retrain.sh`` (``runs/ship/NAME-s0.pt``) into
``agents/policies/NAME.pt``, under their shipped names, with the training's provenance unchanged
except ``shipped_as``. Prints each file's actor hash."""
from __future__ import annotations

import sys
from pathlib import Path

from agents.mlp import actor_hash, load_actor, save_actor

ROOT = Path(__file__).resolve().parents[2]
NAMES = ("ddpg", "td3", "sac", "ppo", "ddpg-dr", "td3-dr")


def main(names=NAMES) -> None:
    for name in names:
        src = ROOT / "runs" / "ship" / f"{name}-s0.pt"
        actor, meta = load_actor(src)
        provenance = dict(meta["provenance"])
        provenance["shipped_as"] = f"{name} (copied from runs/ship/{name}-s0.pt by experiments/ship/ship.py)"
        save_actor(ROOT / "agents" / "policies" / f"{name}.pt", actor, agent=name, provenance=provenance)
        print(f"{name}: {actor_hash(actor)} from {src.relative_to(ROOT)}")


if __name__ == "__main__":
    main(tuple(sys.argv[1:]) or NAMES)
