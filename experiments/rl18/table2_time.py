"""When a training run's periodic sim1 evaluations first met the paper's Tables 1 and 2 (quoted).

For each training checkpoint (``avcbench train`` / ``avcbench bench`` writes them), reads the periodic
evaluations it keeps (``rl_common.quick_eval``: `fir`/`sim1`, 4.5 s after 1.5 s, median over exciter
seeds 1000 and 1001) and prints, per evaluation, the Table 1 sensors and Table 2 cells met, and the
first evaluation that met all 4 + 12 (plant-steps and wall time from the run's learning curve). These
are the short periodic evaluations, not the 30-s scores of ``avcbench evaluate``.

    .venv/bin/python experiments/rl18/table2_time.py CKPT [CKPT ...]
"""
import sys

import torch

from bench.tables import paper_reference_rows


def main(paths: list[str]) -> None:
    ref = paper_reference_rows()["sim1"]
    t1 = ref["rms_reduction_pct"]
    t2 = [ref["peak_reduction_pct"][s] for s in (1, 2, 3, 4)]
    for path in paths:
        ex = torch.load(path, weights_only=False, map_location="cpu")["extra"]
        wall = {r["plant_steps"]: r["wall_s"] for r in ex["curve"] if r.get("sim1_worst_psd_pct", "") != ""}
        first = None
        print(path)
        for steps, ev in ex["evals"]:
            n1 = sum(r >= t for r, t in zip(ev["rms_red_pct"], t1))
            n2 = sum(p >= t for row, trow in zip(ev["psd_red_pct"], t2) for p, t in zip(row, trow))
            print(f"  {steps / 1e6:7.2f} M  {wall.get(steps, float('nan')):7.1f} s  Table 1 {n1}/4  Table 2 {n2}/12  "
                  f"worst peak {ev['worst_psd_pct']:5.1f} %")
            if first is None and n1 == 4 and n2 == 12 and ev["stable"]:
                first = (steps, wall.get(steps))
        print("  first met both: " + ("never" if first is None else f"{first[0] / 1e6:.2f} M plant-steps, {first[1]} s"))


if __name__ == "__main__":
    main(sys.argv[1:])
