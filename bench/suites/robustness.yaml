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
  `ddpg-crn-g99-aos1-b256-r9998@fir` is the paper's DDPG trained from zero on `fir` (no teacher; 3
  training seeds, the recipe of leaderboard/pure-ddpg.md); the other learning agents are the shipped
  policies (`reinforce`: pure RL, seed 0 of leaderboard/reinforce.md).

require_all: false

define:
  # the paper's DDPG trained from zero on fir without a teacher: the recipe of suite pure-ddpg's arm of the
  # same name (3 training seeds; its trainings share that suite's cache keys), leaderboard/pure-ddpg.md
  ddpg-crn-g99-aos1-b256-r9998@fir: {train: {agent: ddpg, plant: fir, steps: 400000, seeds: [0, 1, 2],
                 set: {threads: 1, eval_every_steps: 25000, gamma: 0.99, exciter_groups: 1,
                       cross_row_reward: true, explore_white_v: 0.1, explore_sigma_init_v: 0,
                       explore_sigma_end_v: 0, n_step: 50, critic_bilinear: true, critic_past_actions: true,
                       critic_warmup_updates: 2000, lr_critic: 0.0005, lr_actor: 0.000003,
                       loop_radius_max: 0.9998, loop_shield: tangent, loop_check_every: 20,
                       actor_obs_scale: 1, batch_size: 256}}}

evaluation: {seconds: 10, warmup: 2, model: fir}

grids:
  - controllers: &controllers [none, fxlms, fxlms-fb, fxlms-id, lqg, bound, ddpg, td3, sac, ppo, ddpg-dr, td3-dr,
                               reinforce, ddpg-crn-g99-aos1-b256-r9998@fir]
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
