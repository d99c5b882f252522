"""Refit a DDPG checkpoint's critic on the current loop's data alone, with its actor frozen.

Copies CKPT to OUT and resumes it for EXTRA more plant-steps with ``critic_warmup_updates`` raised
above the run's update count, so only the critic (and the targets) move. On resume the replay starts
empty, so the critic is fitted to transitions of the checkpoint's actor only, not to the older,
weaker actors a training run's replay holds. Then `experiments/rl11/critic_direction.py OUT` says
whether the refitted critic points where the exact one does.

    .venv/bin/python experiments/rl12/critic_refit.py CKPT OUT EXTRA
"""
import shutil
import sys

from agents import ddpg
from agents.rl_common import config_from_dict, load_checkpoint


def main(ckpt: str, out: str, extra: int) -> None:
    payload = load_checkpoint(ckpt, "ddpg")
    cfg = config_from_dict(ddpg.DDPGConfig, {**payload["config"],
                                             "total_steps": int(payload["extra"]["steps"]) + int(extra),
                                             "critic_warmup_updates": 10**9})
    shutil.copyfile(ckpt, out)
    res = ddpg.train(cfg, out, resume=True, progress=False)
    print(f"{out}: critic refitted for {res['plant_steps'] - payload['extra']['steps']} plant-steps, "
          f"{res['updates'] - payload['extra']['updates']} updates, actor frozen")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]))
