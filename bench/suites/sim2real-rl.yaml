# Issue 8, part 3, the learning agents: DDPG and TD3 retrained from scratch on `fir`, `ode` and
# `ode-corrected` (3 training seeds each, the budget of the `full` suite), evaluated on `rig` like
# sim2real.yaml. NOT run on the team's 2 shared cores: 15 trainings of 200000 environment steps
# are hours of CPU here. Run it on Ray or overnight:
#   avcbench bench sim2real-rl --backend ray      (resumable; checkpoints cached under OUT/checkpoints)
description: >-
  DDPG/TD3 trained on `fir`, `ode` and `ode-corrected` (3 training seeds each), evaluated on `rig`
  (emulated experiments) under sim1, exp2, exp3 and a 55 Hz sine; 30 s scored after 5 s.

require_all: false

evaluation: {seconds: 30, warmup: 5, model: fir}

define:
  ddpg@fir: {train: {agent: ddpg, plant: fir, steps: 200000, seeds: [0, 1, 2]}}
  ddpg@ode: {train: {agent: ddpg, plant: ode, steps: 200000, seeds: [0, 1, 2]}}
  ddpg@ode-corrected: {train: {agent: ddpg, plant: ode-corrected, steps: 200000, seeds: [0, 1, 2]}}
  td3@fir: {train: {agent: td3, plant: fir, steps: 200000, seeds: [0, 1, 2]}}
  td3@ode: {train: {agent: td3, plant: ode, steps: 200000, seeds: [0, 1, 2]}}
  td3@ode-corrected: {train: {agent: td3, plant: ode-corrected, steps: 200000, seeds: [0, 1, 2]}}

grids:
  - controllers: [none, ddpg@fir, ddpg@ode, ddpg@ode-corrected, td3@fir, td3@ode, td3@ode-corrected]
    plants: [rig]
    scenarios: [sim1, exp2, exp3, "tones:55"]
    seeds: [0]
  - controllers: [ddpg@fir, ddpg@ode, ddpg@ode-corrected]
    plants: [rig]
    scenarios: [sim1]
    seeds: [0]
    sim_vs_experiment: fir

leaderboard:
  title: "Sim-to-real of retrained agents on the rig emulator (suite sim2real-rl)"
  page: sim2real-rl.md
  results: sim2real-rl.json
  figures: figures
  study: sim2real
