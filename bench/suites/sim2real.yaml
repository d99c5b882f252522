# Issue 8, part 3 (shell): sim-to-real on the rig emulator. Controllers trained/designed on `fir`,
# on `ode` and on `ode-corrected`, evaluated on `rig` (the paper's Experiments #1-#3 and the 55 Hz
# sine of its Section 5). Its own page leaderboard/sim2real.md.
description: >-
  Sim-to-real with the rig emulator as the hardware: DDPG/TD3 trained on `fir`, `ode` and
  `ode-corrected` (3 training seeds each), FxLMS designed on `fir`; evaluated on `rig`.

require_all: false

evaluation: {seconds: 30, warmup: 5, model: fir}

define:
  ddpg@fir: {train: {agent: ddpg, plant: fir, steps: 200000, seeds: [0, 1, 2]}}
  ddpg@ode: {train: {agent: ddpg, plant: ode, steps: 200000, seeds: [0, 1, 2]}}
  ddpg@ode-corrected: {train: {agent: ddpg, plant: ode-corrected, steps: 200000, seeds: [0, 1, 2]}}
  td3@fir: {train: {agent: td3, plant: fir, steps: 200000, seeds: [0, 1, 2]}}
  td3@ode: {train: {agent: td3, plant: ode, steps: 200000, seeds: [0, 1, 2]}}

grids:
  - controllers: [none, fxlms, ddpg, ddpg@fir, ddpg@ode, ddpg@ode-corrected, td3@fir, td3@ode]
    plants: [rig]
    scenarios: [sim1, exp2, exp3, "tones:55"]
    seeds: [0, 1, 2]

leaderboard:
  title: "Sim-to-real on the rig emulator (suite sim2real)"
  page: sim2real.md
  results: sim2real.json
  figures: figures
  psd:
    - {plant: rig, scenario: sim1}
