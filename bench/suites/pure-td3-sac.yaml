# Issue 5: TD3 and SAC beside the paper's DDPG, from the near-zero actor (no teacher) on `fir`, with the
# recipe of the best pure-DDPG arm (`ddpg-crn-g99-aos1-b256-r9998@fir` of suite pure-ddpg): common random
# numbers for the critic (one exciter realisation for the 64 rows, each row's reward against the other
# rows'), gamma 0.99, 50-step returns, a bilinear critic head that also sees the past drives, a 2,000-update
# critic warm-up, the actor's observation scale 1, 256 transitions per gradient step, and the obs = 0 loop
# shielded at radius 0.9998 by the tangent step. Same budget for all three: 400,000 plant-steps x 3
# training seeds. SAC explores by its own policy, so the recipe's `explore_*` settings (DDPG's and TD3's
# 0.1 V white drive noise) are not given to it (it refuses them). Each actor file keeps the best periodic
# sim1 evaluation (exciter seeds 1000+): model selection on the test tones, reported as such.
#   avcbench bench pure-td3-sac   (resumable; the 9 trainings are cached under OUT/checkpoints; the DDPG
#                                  arm's key is the one of pure-ddpg, robustness and sim2real)
description: >-
  TD3 and SAC beside pure DDPG on `fir`: the best pure-DDPG recipe (no teacher; common random numbers for
  the critic, gamma 0.99, 50-step returns, bilinear critic head with the past drives, actor observation
  scale 1, batch 256, loop shielded at 0.9998), the same 400,000 plant-steps x 3 training seeds for each
  agent; the best periodic sim1 evaluation kept (model selection, exciter seeds 1000+). Scored on `fir`
  (simulation) and on `rig` (emulated experiments) under sim1, exp2, exp3 and a 55 Hz sine, 30 s after 5 s.

require_all: false

evaluation: {seconds: 30, warmup: 5, model: fir}

define:
  ddpg-crn-g99-aos1-b256-r9998@fir: {train: {agent: ddpg, plant: fir, steps: 400000, seeds: [0, 1, 2],
                 set: &recipe {threads: 1, eval_every_steps: 25000, gamma: 0.99, exciter_groups: 1,
                       cross_row_reward: true, explore_white_v: 0.1, explore_sigma_init_v: 0,
                       explore_sigma_end_v: 0, n_step: 50, critic_bilinear: true, critic_past_actions: true,
                       critic_warmup_updates: 2000, lr_critic: 0.0005, lr_actor: 0.000003,
                       loop_radius_max: 0.9998, loop_shield: tangent, loop_check_every: 20,
                       actor_obs_scale: 1, batch_size: 256}}}
  td3-crn-g99-aos1-b256-r9998@fir: {train: {agent: td3, plant: fir, steps: 400000, seeds: [0, 1, 2], set: *recipe}}
  sac-crn-g99-aos1-b256-r9998@fir: {train: {agent: sac, plant: fir, steps: 400000, seeds: [0, 1, 2],
                 set: {threads: 1, eval_every_steps: 25000, gamma: 0.99, exciter_groups: 1,
                       cross_row_reward: true, n_step: 50, critic_bilinear: true, critic_past_actions: true,
                       critic_warmup_updates: 2000, lr_critic: 0.0005, lr_actor: 0.000003,
                       loop_radius_max: 0.9998, loop_shield: tangent, loop_check_every: 20,
                       actor_obs_scale: 1, batch_size: 256}}}

grids:
  - controllers: [none, ddpg-crn-g99-aos1-b256-r9998@fir, td3-crn-g99-aos1-b256-r9998@fir,
                  sac-crn-g99-aos1-b256-r9998@fir]
    plants: [fir, rig]
    scenarios: [sim1, exp2, exp3, "tones:55"]
    seeds: [0]

leaderboard:
  title: "TD3 and SAC beside pure DDPG, one recipe and budget (suite pure-td3-sac)"
  page: pure-td3-sac.md
  results: pure-td3-sac.json
  figures: figures
