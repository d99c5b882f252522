# Issue 8, part 1: the mismatch sweep. Every controller designed or trained on nominal `fir`,
# evaluated on 32 fixed members (seeds 0..31) of each perturbation tier under sim1, exp2 and noise.
# Each tier's 32 members run as ONE batched closed loop per controller and scenario (`batch: true`:
# row r = member r, exciter seed r), split into one record per member. Page: leaderboard/robustness.md
# (bench/studies.py: median / worst case / enhancement rate, reduction against the measured path error).
#
# Budget: 10 s scored after 2 s (the paper: 30 s); 5 classical controllers x 3 tiers x 3 scenarios =
# 45 batched runs plus 15 nominal cells, measured ~4 min on the 2 shared cores (see the page).
description: >-
  Plant mismatch: controllers designed/trained on nominal `fir`, evaluated on members 0..31 of each
  perturbation tier (fixed seed lists; member k is scored with exciter seed k), 10 s scored after 2 s.

require_all: false

evaluation: {seconds: 10, warmup: 2, model: fir}

grids:
  - controllers: &controllers [none, fxlms, fxlms-fb, fxlms-id, lqg, bound, ddpg, td3, sac, ppo, ddpg-dr, td3-dr]
    plants: [fir]
    scenarios: [sim1, exp2, noise]
    seeds: [0]
  - controllers: *controllers
    plants:
      - {perturbed: easy, members: 32, first: 0, batch: true}
      - {perturbed: medium, members: 32, first: 0, batch: true}
      - {perturbed: hard, members: 32, first: 0, batch: true}
    scenarios: [sim1, exp2, noise]

leaderboard:
  title: "Robustness under plant mismatch (suite robustness)"
  page: robustness.md
  results: robustness.json
  figures: figures
  study: robustness
