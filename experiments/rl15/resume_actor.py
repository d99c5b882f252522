"""Resume a DDPG checkpoint whose actor a critic-only refit froze, with the actor training again.

`experiments/rl12/critic_refit.py` resumes a copy with ``critic_warmup_updates`` above the run's update
count, so only the critic moves. This script takes such a copy (or any DDPG checkpoint), sets
``critic_warmup_updates`` back to WARMUP (default: the original run's 2,000, which the update count is
already past, so the actor steps at once) and resumes it for EXTRA more plant-steps into OUT. On resume
the replay starts empty again, as it does for every `avcbench train --resume`.

    .venv/bin/python experiments/rl15/resume_actor.py CKPT OUT EXTRA [WARMUP]
"""
import shutil
import sys

from agents import ddpg
from agents.rl_common import config_from_dict, load_checkpoint


def main(ckpt: str, out: str, extra: int, warmup: int = 2000) -> None:
    payload = load_checkpoint(ckpt, "ddpg")
    cfg = config_from_dict(ddpg.DDPGConfig, {**payload["config"],
                                             "total_steps": int(payload["extra"]["steps"]) + int(extra),
                                             "critic_warmup_updates": int(warmup)})
    shutil.copyfile(ckpt, out)
    res = ddpg.train(cfg, out, resume=True, progress=False)
    print(f"{out}: resumed with the actor training for {res['plant_steps'] - payload['extra']['steps']} "
          f"plant-steps, {res['updates'] - payload['extra']['updates']} updates")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]), *(int(v) for v in sys.argv[4:5]))
