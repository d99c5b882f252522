# Issue 8, part 3: sim-to-real with the rig emulator as the hardware (every rig number is an
# "emulated experiment"). Page: leaderboard/sim2real.md (bench/studies.py), the paper's tables
# side by side with ours.
#   (a) designed/trained on `fir`, on `rig` under sim1/exp2/exp3 (the paper's Experiments #1-#3);
#   (b) designed on `ode` (the paper's 3-DOF model), on `rig` under a 55 Hz sine (its Section 5);
#   (c) designed on `ode-corrected` (the residual loop's model), on `rig` under the 55 Hz sine and sim1;
#   (d) simulation (`fir`) vs emulated experiment (`rig`): NMSE of the sensor and actuator signals.
# The model-based classical controllers take their design model from `model:` (FxLMS, feedback FxLMS:
# the secondary paths; LQG: every path). RL agents trained on `ode` / `ode-corrected` are in
# sim2real-rl.yaml (`train` controllers): not run here, see its header for the budget. One fir-trained
# pure DDPG recipe is (about 9 min of training with --jobs 2, or none when pure-ddpg's cache is present).
# Records of the paper's length: 30 s scored after 5 s; one exciter seed (0).
description: >-
  Sim-to-real with the rig emulator as the hardware: classical controllers designed on `fir`, `ode`
  and `ode-corrected`, the shipped policies (trained on `fir`) and the paper's DDPG trained from zero on
  `fir` without a teacher (`ddpg-crn-g99-aos1-b256-r9998@fir`, 3 training seeds; the recipe of
  leaderboard/pure-ddpg.md), evaluated on `rig`, 30 s scored after 5 s, exciter seed 0.

require_all: false

evaluation: {seconds: 30, warmup: 5, model: fir}

define:
  fxlms@ode: {controller: fxlms, model: ode}
  fxlms-fb@ode: {controller: fxlms-fb, model: ode}
  lqg@ode: {controller: lqg, model: ode}
  fxlms@ode-corrected: {controller: fxlms, model: ode-corrected}
  fxlms-fb@ode-corrected: {controller: fxlms-fb, model: ode-corrected}
  lqg@ode-corrected: {controller: lqg, model: ode-corrected}
  # the same LQG with the design-time rule "the compensator itself must be stable" (agents/lqr.py):
  # the least sensor noise (1e-3 V * 10^(k/8)) whose compensator has no pole outside the unit circle
  lqg-sc: {controller: lqg, options: {stable_compensator: true}}
  lqg-sc@ode: {controller: lqg, model: ode, options: {stable_compensator: true}}
  lqg-sc@ode-corrected: {controller: lqg, model: ode-corrected, options: {stable_compensator: true}}
  # the default effort weight (0.1) suits fir's actuator gains; our 3-DOF model's are 6x smaller in
  # 50-60 Hz (0.036 vs 0.207 V/V RMS), so with it the ode design barely acts even on its own model.
  # 1e-5 lets it control its own model (the paper's reward has no effort term)
  lqg-loweffort@ode: {controller: lqg, model: ode, options: {effort_weight: 1.0e-5}}
  # fxlms-id identifies the plant it runs on; the rig rings longer than the 50-tap model: 150 taps from 3 s
  fxlms-id-150: {controller: fxlms-id, options: {id_taps: 150, id_seconds: 3.0}}
  # the paper's DDPG from the near-zero actor (no teacher) on fir: the recipe of suite pure-ddpg's arm of
  # the same name (3 training seeds; its trainings share that suite's cache keys), leaderboard/pure-ddpg.md
  ddpg-crn-g99-aos1-b256-r9998@fir: {train: {agent: ddpg, plant: fir, steps: 400000, seeds: [0, 1, 2],
                 set: {threads: 1, eval_every_steps: 25000, gamma: 0.99, exciter_groups: 1,
                       cross_row_reward: true, explore_white_v: 0.1, explore_sigma_init_v: 0,
                       explore_sigma_end_v: 0, n_step: 50, critic_bilinear: true, critic_past_actions: true,
                       critic_warmup_updates: 2000, lr_critic: 0.0005, lr_actor: 0.000003,
                       loop_radius_max: 0.9998, loop_shield: tangent, loop_check_every: 20,
                       actor_obs_scale: 1, batch_size: 256}}}

grids:
  # (a) designed/trained on fir: the paper's Experiments #1-#3
  - controllers: [none, fxlms, fxlms-fb, fxlms-id, fxlms-id-150, lqg, bound, ddpg, td3, sac, ppo, ddpg-dr, td3-dr,
                  ddpg-crn-g99-aos1-b256-r9998@fir]
    plants: [rig]
    scenarios: [sim1, exp2, exp3]
    seeds: [0]
  # (b), (c): the design model changes, the rig stays; fir-designed rows for comparison
  - controllers: [none, fxlms, fxlms-fb, lqg, lqg-sc, ddpg, fxlms@ode, fxlms-fb@ode, lqg@ode, lqg-sc@ode, lqg-loweffort@ode,
                  fxlms@ode-corrected, fxlms-fb@ode-corrected, lqg@ode-corrected, lqg-sc@ode-corrected]
    plants: [rig]
    scenarios: ["tones:55", sim1]
    seeds: [0]
  # (d) simulation on fir vs emulated experiment on rig, same drive (paper: Exp #1)
  - controllers: [fxlms, fxlms-fb, lqg, ddpg, ddpg-crn-g99-aos1-b256-r9998@fir]
    plants: [rig]
    scenarios: [sim1]
    seeds: [0]
    sim_vs_experiment: fir

leaderboard:
  title: "Sim-to-real on the rig emulator (suite sim2real)"
  page: sim2real.md
  results: sim2real.json
  figures: figures
  psd:
    - {plant: rig, scenario: sim1}
    - {plant: rig, scenario: "tones:55"}
  study: sim2real
