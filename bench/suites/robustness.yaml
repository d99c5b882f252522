# Issue 8, part 1 (shell): the mismatch sweep. Every controller designed or trained on nominal `fir`,
# evaluated on 32 fixed members of each tier under sim1, exp2 and noise. Its own page
# leaderboard/robustness.md. The enhancement-rate tables and the reduction-vs-perturbation figure
# are to be added to the leaderboard for this suite (issue 8).
description: >-
  Plant mismatch: controllers designed/trained on nominal `fir`, evaluated on members 0..31 of each
  perturbation tier (fixed seed lists), 10 s scored after 2 s.

require_all: false

evaluation: {seconds: 10, warmup: 2, model: fir}

grids:
  - controllers: [none, fxlms, fxlms-fb, lqg, bound, ddpg, td3, sac, ppo, ddpg-dr, td3-dr]
    plants:
      - fir
      - {perturbed: easy, members: 32, first: 0}
      - {perturbed: medium, members: 32, first: 0}
      - {perturbed: hard, members: 32, first: 0}
    scenarios: [sim1, exp2, noise]
    seeds: [0]

leaderboard:
  title: "Robustness under plant mismatch (suite robustness)"
  page: robustness.md
  results: robustness.json
  figures: figures
