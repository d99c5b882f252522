"""Does a model's verdict on an actor's loop match the rig emulator's? (policies README, session 20)

Per actor file: the 30-s sim1 scores (after 5 s, seed 0, ``bench.evaluate.evaluate``) on the rig
emulator (emulated experiments) and on MODEL, and the actor's obs = 0 loop on MODEL
(``linear_loop_radius``). One tab-separated row per actor, to stdout:

    actor, rig RMS reduction % x4, rig worst PSD-peak %, MODEL RMS % x4, MODEL worst PSD-peak %,
    loop radius on MODEL, its frequency (Hz), verdicts (rig, MODEL run, MODEL run and radius < 1)

A verdict is "amplifies" when some sensor's RMS reduction is negative.

    .venv/bin/python experiments/rl20/verdicts.py MODEL ACTOR [ACTOR ...]     # MODEL e.g. fir-broadband
"""
import sys

from agents.mlp import load_actor
from agents.rl_common import linear_loop_radius
from bench.evaluate import evaluate
from plants.registry import design_model_weights


def scores(actor: str, plant: str):
    res = evaluate(actor, plant=plant, scenario="sim1", seconds=30, warmup=5).results[0]
    rms = [float(x) for x in res["rms"]["reduction_pct"]]
    return rms, min(float(p["reduction_pct"]) for p in res["psd_peaks"])


def main(model: str, actors: list) -> None:
    weights = design_model_weights(model)
    for name in actors:
        rig_rms, rig_peak = scores(name, "rig")
        mod_rms, mod_peak = scores(name, model)
        loop = linear_loop_radius(load_actor(name)[0], weights=weights)
        verdict = lambda amplifies: "amplifies" if amplifies else "holds"  # noqa: E731
        row = [name, *(f"{x:.1f}" for x in rig_rms), f"{rig_peak:.1f}", *(f"{x:.1f}" for x in mod_rms),
               f"{mod_peak:.1f}", f"{loop['radius']:.5f}", f"{loop['frequency_hz']:.1f}",
               verdict(min(rig_rms) < 0), verdict(min(mod_rms) < 0),
               verdict(min(mod_rms) < 0 or loop["radius"] >= 1.0)]
        print("\t".join(row), flush=True)


if __name__ == "__main__":
    if len(sys.argv) < 3:
        raise SystemExit(__doc__)
    main(sys.argv[1], sys.argv[2:])
