# Issue 5: REINFORCE (agents/reinforce.py), the score-function policy gradient, from the near-zero actor on
# `fir`: no teacher, no critic network, no replay. Its defaults are session 16's measured recipe
# (experiments/rl15/mc_dpg_path.py, agents/policies/README.md, "REINFORCE as an agent"): 64 rows sharing one
# exciter realisation, each sample's 300-sample return taken against the other rows' (common random numbers),
# white drive noise 0.1 V, one Adam step per 100 samples (3e-5, then 1e-5 for the last fifth), the obs = 0 loop
# shielded at 0.9998 on `fir`. 64,000,000 plant-steps (10,000 updates) x 3 training seeds. The actor file keeps
# the best periodic sim1 evaluation (every 2.56 M plant-steps, exciter seeds 1000+): model selection on the
# test tones, reported as such, as for every trained arm here.
# A second arm changes one setting, the policy's white drive noise 0.1 V -> 0.03 V (session 18): the noise is
# also what the training cost penalises, so it sets how far the loop's gain goes (see the page and
# agents/policies/README.md, "The drive noise sets the ceiling").
#   avcbench bench reinforce     (resumable; 40 min with --jobs 2 on the 2-core AMD EPYC VM for both arms, session 18)
description: >-
  REINFORCE on `fir` (`agents/reinforce.py`): the score-function policy gradient of the Gaussian exploration
  policy from the near-zero actor (no teacher, no critic network, no replay), 300-sample returns against the
  other rows' (64 rows sharing one exciter realisation), 64,000,000 plant-steps x 3 training seeds, the obs = 0
  loop shielded at 0.9998 on `fir`; the best periodic sim1 evaluation kept (model selection, exciter seeds
  1000+). Scored on `fir` (simulation) and on `rig` (emulated experiments) under sim1, exp2, exp3 and the
  training exciter `noise`, 30 s after 5 s. Compare with the PPO arms of `pure-rl` and the DDPG arms of
  `pure-ddpg`. The arm `reinforce-w30mv@fir` changes one setting, the policy's white drive noise 0.1 V ->
  0.03 V.

require_all: false

evaluation: {seconds: 30, warmup: 5, model: fir}

define:
  reinforce@fir: {train: {agent: reinforce, plant: fir, steps: 64000000, seeds: [0, 1, 2], set: {threads: 1}}}
  reinforce-w30mv@fir: {train: {agent: reinforce, plant: fir, steps: 64000000, seeds: [0, 1, 2],
                                set: {threads: 1, explore_white_v: 0.03}}}

grids:
  - controllers: [none, reinforce@fir, reinforce-w30mv@fir]
    plants: [fir, rig]
    scenarios: [sim1, exp2, exp3, noise]
    seeds: [0]

leaderboard:
  title: "REINFORCE (no teacher, no critic network) on fir and on the rig emulator (suite reinforce)"
  page: reinforce.md
  results: reinforce.json
  figures: figures
