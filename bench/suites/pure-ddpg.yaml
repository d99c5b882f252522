# Issue 5 / 8: the paper's DDPG from the near-zero actor (no teacher) on `fir`, with common random
# numbers for its critic, and what its policies do on the rig emulator. All 64 training rows share one
# exciter realisation (`exciter_groups: 1`) and each row's stored reward is taken against the mean of
# the other rows' at the same step (`cross_row_reward`); white exploration (0.1 V), 50-step returns,
# a bilinear critic head that also sees the past drives, a 2,000-update critic warm-up, and the
# small-signal loop (obs = 0) shielded at radius 0.999 by the tangent step, checked every 20 updates
# and before every periodic evaluation. The recipe was chosen on seed 1 among four shield /
# learning-rate variants (agents/policies/README.md, "Common random numbers for DDPG's critic"). The
# actor file keeps the best periodic sim1 evaluation (`select: sim1-worst-psd`, exciter seeds 1000+):
# model selection on the test tones, reported as such. The PPO arms of the same study are the suite
# `pure-rl` (leaderboard/pure-rl.md), same evaluation grid.
# The arm ddpg-crn-g99@fir changes one setting, the discount (0.95 -> 0.99); ddpg-crn-g99-aos1@fir
# changes one more, the actor's observation scale (10 -> 1; the critic keeps 10).
# Two arms of session 13 change two more settings: 256 transitions per gradient step and the bound at
# 0.9995 / 0.9998. Each arm names the arm it changes (`<<: *anchor`, a YAML merge key) and the settings it
# changes; its own keys override the merged ones.
#   avcbench bench pure-ddpg     (resumable; 19 min with --jobs 2 on the 2-core VM of session 12 for three arms)
description: >-
  Pure DDPG on `fir`: the paper's agent from the near-zero actor (no teacher), 400,000 plant-steps x 3
  training seeds, with common random numbers for its critic (one exciter realisation shared by the 64
  rows, each row's reward taken against the other rows'), white exploration, 50-step returns, a
  bilinear critic head that also sees the past drives, and the obs = 0 loop shielded at 0.999; the
  best periodic sim1 evaluation kept (model selection, exciter seeds 1000+). Scored on `fir`
  (simulation) and on `rig` (emulated experiments) under sim1, exp2, exp3 and a 55 Hz sine, 30 s
  after 5 s. A second arm changes one setting, the discount 0.95 -> 0.99; a third changes one more, the
  actor's own observation scale 10 -> 1 (`actor_obs_scale`; the critic keeps 10), which keeps its tanh
  layers near-linear at the exciter's amplitude. Two more arms change two more settings, 256
  transitions per gradient step (64 before) and the shield's bound at 0.9995 or 0.9998 (0.999 before).
  Compare with the PPO arms of `pure-rl`.

require_all: false

evaluation: {seconds: 30, warmup: 5, model: fir}

define:
  ddpg-crn@fir: {train: {agent: ddpg, plant: fir, steps: 400000, seeds: [0, 1, 2],
                 set: &crn {threads: 1, eval_every_steps: 25000, gamma: 0.95, exciter_groups: 1,
                       cross_row_reward: true, explore_white_v: 0.1, explore_sigma_init_v: 0,
                       explore_sigma_end_v: 0, n_step: 50, critic_bilinear: true, critic_past_actions: true,
                       critic_warmup_updates: 2000, lr_critic: 0.0005, lr_actor: 0.000003,
                       loop_radius_max: 0.999, loop_shield: tangent, loop_check_every: 20}}}
  # the same recipe with one change, the discount 0.95 -> 0.99: fir's secondary paths carry most of their
  # energy at lags 40-49, and 0.95^k there turns the discounted gradient uphill at 46-50 Hz
  # (experiments/rl10/discount_bias.py; agents/policies/README.md, "The discount")
  ddpg-crn-g99@fir: {train: {agent: ddpg, plant: fir, steps: 400000, seeds: [0, 1, 2],
                 set: {<<: *crn, gamma: 0.99}}}
  # and one more change, the actor's observation scale 10 -> 1: at 10 the sensors' ~0.1 V reach its first
  # tanh layer at ~1, where the actor keeps only 2/3 of its small-signal gain, and the critic (which sees
  # the large-signal loop) then points uphill at the shield's bound (experiments/rl11/critic_direction.py;
  # agents/policies/README.md, "A critic refitted on the current loop, and the tanh actor's two gains")
  ddpg-crn-g99-aos1@fir: {train: {agent: ddpg, plant: fir, steps: 400000, seeds: [0, 1, 2],
                 set: &aos1 {<<: *crn, gamma: 0.99, actor_obs_scale: 1}}}
  # and two more changes, session 13: 256 transitions per gradient step (64 before; the critic's fit of the
  # current loop and the actor's gradient average 4x the samples, same number of updates), and the shield's
  # bound at 0.9995 or 0.9998 (0.999 before). Every near-linear run meets its bound at the 48.5 Hz pole within
  # 25,000 plant-steps of the actor's fast phase and its best evaluation is at or just after that point, so
  # the bound sets how much gain it keeps (agents/policies/README.md, "A larger batch and a looser bound")
  ddpg-crn-g99-aos1-b256-r9995@fir: {train: {agent: ddpg, plant: fir, steps: 400000, seeds: [0, 1, 2],
                 set: {<<: *aos1, batch_size: 256, loop_radius_max: 0.9995}}}
  ddpg-crn-g99-aos1-b256-r9998@fir: {train: {agent: ddpg, plant: fir, steps: 400000, seeds: [0, 1, 2],
                 set: {<<: *aos1, batch_size: 256, loop_radius_max: 0.9998}}}

grids:
  - controllers: [none, ddpg-crn@fir, ddpg-crn-g99@fir, ddpg-crn-g99-aos1@fir, ddpg-crn-g99-aos1-b256-r9995@fir,
                  ddpg-crn-g99-aos1-b256-r9998@fir]
    plants: [fir, rig]
    scenarios: [sim1, exp2, exp3, "tones:55"]
    seeds: [0]

leaderboard:
  title: "Pure DDPG (no teacher, common random numbers for the critic) on fir and on the rig emulator (suite pure-ddpg)"
  page: pure-ddpg.md
  results: pure-ddpg.json
  figures: figures
