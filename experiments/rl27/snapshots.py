"""``avcbench train ...`` that also keeps a copy of every training checkpoint, named
``OUT.at{plant-steps}.ckpt`` beside ``OUT`` (set ``--set checkpoint_every_s=S`` for how often): the run
itself is unchanged. For measurements along a run (``experiments/rl27/imc_critic_along_run.py``).

    .venv/bin/python experiments/rl27/snapshots.py train ddpg --plant fir ... --out runs/rl27/X.ckpt
"""
import shutil
import sys
from pathlib import Path

from agents import rl_common

_save = rl_common.save_checkpoint


def save_checkpoint(out, agent, cfg, modules, extra):
    _save(out, agent, cfg, modules, extra)
    out = Path(out)
    shutil.copyfile(out, out.with_name(f"{out.stem}.at{int(extra['steps'])}.ckpt"))


rl_common.save_checkpoint = save_checkpoint

if __name__ == "__main__":
    from bench.cli import main

    main(sys.argv[1:])
