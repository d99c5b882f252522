"""Enhancement rate of actor files on one perturbation tier, counted as `avcbench bench robustness` does.

Members 0..31 of ``perturbed:TIER`` x scenarios sim1, exp2 and noise, 10 s scored after 2 s, member k
with exciter seed k; a cell is "enhanced" by ``bench.studies.member_numbers`` (unbounded, or any
sensor's RMS reduction or the worst PSD-peak reduction below -0.1 percentage point). A quick check for
actors that are not in a suite (leaderboard/robustness.md has the suite's figures; for the shipped
``reinforce`` this script gives the page's 69 % on easy and 98 % on medium).

    .venv/bin/python experiments/rl19/mismatch_rate.py TIER ACTOR [ACTOR ...]
"""
import sys

from bench.evaluate import evaluate
from bench.studies import member_numbers

SCENARIOS = ("sim1", "exp2", "noise")
MEMBERS = 32


def main(tier: str, actors: list) -> None:
    for actor in actors:
        worse = n = 0
        for k in range(MEMBERS):
            for scenario in SCENARIOS:
                ev = evaluate(actor, plant=f"perturbed:{tier}:{k}", scenario=scenario, seconds=10, warmup=2, seed=k)
                worse += member_numbers(ev.results[0])["enhanced"]
                n += 1
        print(f"{actor} {tier}: {worse}/{n} enhanced ({100 * worse / n:.0f} %)", flush=True)


if __name__ == "__main__":
    if len(sys.argv) < 3:
        raise SystemExit(__doc__)
    main(sys.argv[1], sys.argv[2:])
