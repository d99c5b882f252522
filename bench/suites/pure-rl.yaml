# Issue 5 / 8: pure RL (no teacher) on `fir`, and what its policies do on the rig emulator. PPO with
# its defaults from the near-zero actor, 2,000,000 plant-steps per seed, 3 training seeds. The actor
# file keeps the best periodic sim1 evaluation (`select: sim1-worst-psd`, PPO's default: the best worst
# PSD-peak reduction among evaluations that lower every sensor's RMS, exciter seeds 1000+, never the
# evaluation seed 0): model selection on the test tones, reported as such. The selection rule is the
# one the exploratory runs used (agents/policies/README.md, "Pure PPO"), fixed before this suite ran.
# The second arm adds the stability shield linearised at the rollout's observations
# (`loop_linearise_at: visited`, session 7), same budget and seeds. The third (session 8) trains with
# common random numbers: all 64 rows share one exciter realisation (`exciter_groups: 1`), each row's
# advantage is taken against the mean of the other rows at the same step (`cross_row_baseline`), and
# the small-signal loop (obs = 0) is shielded at radius 0.999 (chosen on seed 0 among 0.998 / 0.999 /
# 0.9995; agents/policies/README.md, "Common random numbers").
#   avcbench bench pure-rl       (resumable; about 30 min with --jobs 2 on the 2-core Intel Xeon VM)
description: >-
  Pure RL on `fir`: PPO from the near-zero actor (no teacher; PPO's defaults), 2,000,000 plant-steps x 3
  training seeds, the best periodic sim1 evaluation kept (model selection, exciter seeds 1000+);
  `ppo-shield@fir` adds the stability shield (the loop linearised at the rollout's observations must keep
  a spectral radius <= 0.998 on `fir`, else the step is shortened); `ppo-crn@fir` trains with common
  random numbers (one exciter realisation shared by the 64 rows, each row's advantage taken against the
  other rows') and the obs = 0 loop shielded at 0.999. Scored on `fir` (simulation) and on
  `rig` (emulated experiments) under sim1, exp2, exp3 and a 55 Hz sine, 30 s after 5 s.

require_all: false

evaluation: {seconds: 30, warmup: 5, model: fir}

define:
  ppo@fir: {train: {agent: ppo, plant: fir, steps: 2000000, seeds: [0, 1, 2],
            set: {threads: 1, eval_every_steps: 50000}}}
  ppo-shield@fir: {train: {agent: ppo, plant: fir, steps: 2000000, seeds: [0, 1, 2],
                   set: {threads: 1, eval_every_steps: 50000, loop_radius_max: 0.998, loop_shield: project,
                         loop_check_every: 48, loop_linearise_at: visited}}}
  ppo-crn@fir: {train: {agent: ppo, plant: fir, steps: 2000000, seeds: [0, 1, 2],
                set: {threads: 1, eval_every_steps: 50000, exciter_groups: 1, cross_row_baseline: true,
                      loop_radius_max: 0.999, loop_shield: project, loop_check_every: 48}}}

grids:
  - controllers: [none, ppo@fir, ppo-shield@fir, ppo-crn@fir]
    plants: [fir, rig]
    scenarios: [sim1, exp2, exp3, "tones:55"]
    seeds: [0]

leaderboard:
  title: "Pure RL (PPO, no teacher) on fir and on the rig emulator (suite pure-rl)"
  page: pure-rl.md
  results: pure-rl.json
  figures: figures
