# The full study: everything of `ci` at the paper's record length (30 s after 5 s), over 3
# exciter seeds, with the learning agents retrained from scratch over 3 training seeds, plus the
# shipped policies for comparison. About 2000 cells, several hours on 2 cores: run it on Ray (`--backend ray`) or overnight;
# it resumes where it stopped.
description: >-
  The paper's record length (30 s scored after 5 s), 3 exciter seeds, the RL agents retrained from
  scratch on `fir` over 3 training seeds (rows `*-retrained`, means over training and exciter seeds).

require_all: false

evaluation: {seconds: 30, warmup: 5, model: fir}

define:
  ddpg-retrained: {train: {agent: ddpg, plant: fir, steps: 200000, seeds: [0, 1, 2]}}
  td3-retrained: {train: {agent: td3, plant: fir, steps: 200000, seeds: [0, 1, 2]}}
  sac-retrained: {train: {agent: sac, plant: fir, steps: 200000, seeds: [0, 1, 2]}}
  ppo-retrained: {train: {agent: ppo, plant: fir, steps: 1000000, seeds: [0, 1, 2]}}

grids:
  - controllers: &all [none, fxlms, fxlms-fb, fxlms-id, lqr, lqg, bound, ddpg, td3, sac, ppo, ddpg-dr, td3-dr, reinforce, reinforce-bb,
                       ddpg-retrained, td3-retrained, sac-retrained, ppo-retrained]
    plants: [fir, ode]
    scenarios: [sim1, exp2, exp3, noise]
    seeds: [0, 1, 2]
  - controllers: [none, fxlms, fxlms-fb, fxlms-id, lqg, bound, ddpg, td3, sac, ppo, ddpg-dr, td3-dr, reinforce, reinforce-bb,   # lqr: simulation only
                  ddpg-retrained, td3-retrained, sac-retrained, ppo-retrained]
    plants: [rig]
    scenarios: [sim1, exp2, exp3, noise]
    seeds: [0, 1, 2]
  # plant mismatch at full length (the wide sweep is the robustness suite)
  - controllers: *all
    plants: [{perturbed: easy, members: 4}, {perturbed: medium, members: 4}, {perturbed: hard, members: 4}]
    scenarios: [sim1, exp2, exp3, noise]
    seeds: [0]

leaderboard:
  title: "avcbench leaderboard (suite full)"
  page: full.md
  results: full.json
  figures: figures
  psd:
    - {plant: fir, scenario: sim1}
    - {plant: rig, scenario: sim1}
