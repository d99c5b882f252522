# The CI suite: every shipped controller (classical and the shipped policies, no training) on the
# identified plant, the rig emulator, one member of each perturbation tier, the ODE model and the
# second identified model `fir-broadband` (from the rig's open-loop broadband record).
# `.ci/run` regenerates this leaderboard (`avcbench bench ci --check`) and fails when a number moves
# beyond the tolerance of bench/check.py or a controller falls below its floor.
#
# Budget: 10 s scored after 2 s warm-up per cell (the paper scores 30 s; 10 s still holds 4 Welch
# segments of 4096 samples), about 200 cells, under 10 minutes on 2 cores; a warm-cache re-run
# takes seconds.
description: >-
  Every controller is designed (or was trained) on the identified `fir` plant; on `rig`, `ode`, the
  perturbed members and `fir-broadband` (a 600-tap FIR identified from the rig's open-loop broadband
  record) it runs on a plant that is not its model (a mismatch, as on hardware).
  Scored on 10 s after a 2 s warm-up (the paper: 30 s), one exciter seed.

# Flip to true once every controller below exists: then a missing one fails the suite before it runs.
require_all: false

evaluation: {seconds: 10, warmup: 2, model: fir}

grids:
  # the identified plant and the rig emulator (emulated experiments), the paper's four scenarios
  - controllers: [none, fxlms, fxlms-fb, fxlms-id, lqr, lqg, bound, ddpg, td3, sac, ppo, ddpg-dr, td3-dr, reinforce, reinforce-bb]
    plants: [fir]
    scenarios: [sim1, exp2, exp3, noise]
    seeds: [0]
  - controllers: [none, fxlms, fxlms-fb, fxlms-id, lqg, bound, ddpg, td3, sac, ppo, ddpg-dr, td3-dr, reinforce, reinforce-bb]   # lqr: simulation only
    plants: [rig]
    scenarios: [sim1, exp2, exp3, noise]
    seeds: [0]
  # plant mismatch: one member of each tier, and the 3-DOF model
  - controllers: [none, fxlms, fxlms-fb, fxlms-id, lqr, lqg, bound, ddpg, td3, sac, ppo, ddpg-dr, td3-dr, reinforce, reinforce-bb]
    plants:
      - {perturbed: easy, members: [0]}
      - {perturbed: medium, members: [0]}
      - {perturbed: hard, members: [0]}
    scenarios: [sim1, noise]
    seeds: [0]
  - controllers: [none, fxlms, fxlms-fb, fxlms-id, lqr, lqg, bound, ddpg, td3, sac, ppo, ddpg-dr, td3-dr, reinforce, reinforce-bb]
    plants: [ode]
    scenarios: [sim1]
    seeds: [0]
  # the second identified model (open-loop broadband record): its verdict on each loop, beside the rig's
  # (lqr: full state of the plant it runs on, 600 taps here: 3 minutes of design, and no rig counterpart)
  - controllers: [none, fxlms, fxlms-fb, fxlms-id, lqg, bound, ddpg, td3, sac, ppo, ddpg-dr, td3-dr, reinforce, reinforce-bb]
    plants: [fir-broadband]
    scenarios: [sim1]
    seeds: [0]

leaderboard:
  title: "avcbench leaderboard (suite ci)"
  page: README.md
  results: results.json
  figures: figures
  psd:
    - {plant: fir, scenario: sim1}
    - {plant: rig, scenario: sim1}

# Scores the shipped controllers must keep (checked by `avcbench bench ci --check`); a deliberate
# change of a controller that lowers one must lower its floor in the same commit.
floors:
  # measured 2026-12-13 with 10 s records (leaderboard/results.json): fxlms 94.3 / 88.6, lqr 96.3, lqg 95.3,
  # fxlms-fb 53.9 (worst PSD-peak reduction, %), bound 100.0 (mean RMS reduction, %); floors ~10 points below
  - {controller: fxlms, plant: fir, scenario: sim1, metric: worst_peak_pct, min: 85}
  - {controller: fxlms, plant: rig, scenario: sim1, metric: worst_peak_pct, min: 75}
  - {controller: fxlms-id, plant: fir, scenario: sim1, metric: worst_peak_pct, min: 90}   # 99.8 (session 3)
  - {controller: fxlms-id, plant: rig, scenario: sim1, metric: worst_peak_pct, min: 50}   # 59.4 (session 3)
  - {controller: fxlms-fb, plant: fir, scenario: sim1, metric: worst_peak_pct, min: 47}  # 57.1 since the step schedule (session 2)
  - {controller: lqr, plant: fir, scenario: sim1, metric: worst_peak_pct, min: 85}
  - {controller: lqg, plant: fir, scenario: sim1, metric: worst_peak_pct, min: 85}
  - {controller: bound, plant: fir, scenario: sim1, metric: mean_rms_pct, min: 95}
  # the shipped policies (measured 2026-12-13, 10 s records: worst peak 94.8 / 91.9 / 95.2 %, mean RMS 82.1 / 82.0 / 82.3 %)
  - {controller: ddpg, plant: fir, scenario: sim1, metric: worst_peak_pct, min: 80}
  - {controller: td3, plant: fir, scenario: sim1, metric: worst_peak_pct, min: 80}
  - {controller: sac, plant: fir, scenario: sim1, metric: worst_peak_pct, min: 80}
  - {controller: ddpg, plant: fir, scenario: sim1, metric: mean_rms_pct, min: 70}
  # the robust clone (measured 2026-12-13, 10 s records: fir/sim1 worst peak 55.6 %, rig/sim1 48.9 %; rig = emulated)
  - {controller: ddpg-dr, plant: fir, scenario: sim1, metric: worst_peak_pct, min: 45}
  - {controller: ddpg-dr, plant: rig, scenario: sim1, metric: worst_peak_pct, min: 40}
  # pure RL (session 17; 10 s records, emulated on rig): fir/sim1 worst peak 87.3 %, mean RMS 68.9 %; rig/sim1 worst peak 83.7 %
  - {controller: reinforce, plant: fir, scenario: sim1, metric: worst_peak_pct, min: 77}
  - {controller: reinforce, plant: fir, scenario: sim1, metric: mean_rms_pct, min: 58}
  - {controller: reinforce, plant: rig, scenario: sim1, metric: worst_peak_pct, min: 70}
  # pure RL at 0.03 V, shielded on fir and fir-broadband, selected on fir-broadband (session 21; the leaderboard's
  # cells, emulated on rig): fir/sim1 worst peak 89.6 %, mean RMS 81.8 %; rig/sim1 worst peak 87.3 %, mean RMS 79.7 %
  - {controller: reinforce-bb, plant: fir, scenario: sim1, metric: worst_peak_pct, min: 82}
  - {controller: reinforce-bb, plant: fir, scenario: sim1, metric: mean_rms_pct, min: 74}
  - {controller: reinforce-bb, plant: rig, scenario: sim1, metric: worst_peak_pct, min: 80}
  - {controller: reinforce-bb, plant: rig, scenario: sim1, metric: mean_rms_pct, min: 72}
