"""Per-seed rows and the cell medians of actor files on fir/sim1 (30 s after 5 s, `avcbench evaluate`),
with the rig's RMS range (an emulated experiment), each file's selection and actor hash. Table 2 cells are counted against the paper's
(*quoted*) ``rl_common.PAPER_SIM1_PEAK_RED_PCT``.

    .venv/bin/python experiments/rl27/seeds_table.py ACTOR.pt ...
"""
import json
import subprocess
import sys

import numpy as np

from agents import rl_common as C
from agents.mlp import actor_hash, load_actor


def evaluate(path: str, plant: str) -> dict:
    out = subprocess.run([".venv/bin/avcbench", "evaluate", path, "--plant", plant, "--scenario", "sim1", "--json"],
                         capture_output=True, text=True, check=True).stdout
    return json.loads(out)


def cells(d: dict) -> tuple:
    rms = np.array(d["rms"]["reduction_pct"])
    peaks = np.array([p["reduction_pct"] for p in d["psd_peaks"]]).reshape(4, 3)
    return rms, peaks


def main(paths) -> None:
    paper = np.array(C.PAPER_SIM1_PEAK_RED_PCT)
    all_rms, all_peaks = [], []
    for p in paths:
        rms, peaks = cells(evaluate(p, "fir"))
        rig = np.array(evaluate(p, "rig")["rms"]["reduction_pct"])
        all_rms.append(rms)
        all_peaks.append(peaks)
        actor, meta = load_actor(p)
        miss = [f"s{i + 1}@{['52', '55', '58'][j]}" for i in range(4) for j in range(3) if peaks[i, j] < paper[i, j]]
        print(f"| {p} | {' / '.join(f'{x:.1f}' for x in rms)} | {peaks.min():.1f} | {int((peaks >= paper).sum())} "
              f"(misses {', '.join(miss) or 'none'}) | {rig.min():.1f} to {rig.max():.1f} | "
              f"{meta['provenance'].get('selected')} | {actor_hash(actor)} |")
    rms, peaks = np.median(all_rms, 0), np.median(all_peaks, 0)
    print(f"| median | {' / '.join(f'{x:.1f}' for x in rms)} | {peaks.min():.1f} | {int((peaks >= paper).sum())} | |")


if __name__ == "__main__":
    main(sys.argv[1:])
