# Issue 8, part 3, the learning agents: DDPG and TD3 trained on `fir`, `ode` and `ode-corrected`
# (3 training seeds each), evaluated on `rig` like sim2real.yaml. Pure RL does not learn this task on
# any plant here (agents/policies/README.md, "Pure RL: what the critic knows"), so the agents use the
# shipped policies' recipe on each training plant: the LQG designed on that plant's model
# (`bc_model`), cloned from its own closed loop on that plant, then RL on the output layer; the final
# weights are kept (`select: final`). A row's design model is its training plant.
# Teacher variants: `ddpg-sc@*` (the LQG with a stable compensator, option stable_compensator) and
# `ddpg-loweffort@ode` (effort weight 1e-5, with which the 3-DOF design acts on its own model).
#   avcbench bench sim2real-rl      (resumable; the 18 DDPG trainings are cached under OUT/checkpoints;
#                                    about 40 min on 2 cores with --jobs 2)

description: >-
  DDPG trained on `fir`, `ode` and `ode-corrected` (3 training seeds each; the recipe of the shipped
  policies with the LQG designed on the training plant's model: the default design, `-sc` with a
  stable compensator, `-loweffort` with effort weight 1e-5), evaluated on `rig` (emulated experiments)
  under sim1, exp2, exp3 and a 55 Hz sine; 30 s scored after 5 s.

require_all: false

evaluation: {seconds: 30, warmup: 5, model: fir}

define:
  ddpg@fir: {train: {agent: ddpg, plant: fir, steps: 200000, seeds: [0, 1, 2], set: &fir
             {threads: 1, bc_teacher: lqg, bc_model: fir, bc_epochs: 0, bc_ridge: 1.0e-6, actor_trainable: last, lr_actor: 3.0e-6,
              select: final, eval_every_steps: 0}}}
  ddpg@ode: {train: {agent: ddpg, plant: ode, steps: 200000, seeds: [0, 1, 2], set: &ode
             {threads: 1, bc_teacher: lqg, bc_model: ode, bc_epochs: 0, bc_ridge: 1.0e-6, actor_trainable: last, lr_actor: 3.0e-6,
              select: final, eval_every_steps: 0}}}
  ddpg@ode-corrected: {train: {agent: ddpg, plant: ode-corrected, steps: 200000, seeds: [0, 1, 2], set: &odec
             {threads: 1, bc_teacher: lqg, bc_model: ode-corrected, bc_epochs: 0, bc_ridge: 1.0e-6, actor_trainable: last,
              lr_actor: 3.0e-6, select: final, eval_every_steps: 0}}}
  # the same recipe with the teacher designed by the rule "the compensator itself is stable"
  # (lqg option stable_compensator, agents/lqr.py). On `ode` the rule keeps the default design (its
  # compensator is stable already: spectral radius 0.972), so ddpg@ode is that row as well.
  ddpg-sc@fir: {train: {agent: ddpg, plant: fir, steps: 200000, seeds: [0, 1, 2], set:
             {threads: 1, bc_teacher: lqg, bc_model: fir, bc_teacher_options: {stable_compensator: true}, bc_epochs: 0,
              bc_ridge: 1.0e-6, actor_trainable: last, lr_actor: 3.0e-6, select: final, eval_every_steps: 0}}}
  ddpg-sc@ode-corrected: {train: {agent: ddpg, plant: ode-corrected, steps: 200000, seeds: [0, 1, 2], set:
             {threads: 1, bc_teacher: lqg, bc_model: ode-corrected, bc_teacher_options: {stable_compensator: true},
              bc_epochs: 0, bc_ridge: 1.0e-6, actor_trainable: last, lr_actor: 3.0e-6, select: final, eval_every_steps: 0,
              eval_plant: ode-corrected}}}
  # the ode teacher with an effort weight that lets it control its own model (1e-5; the default 0.1
  # suits fir's 6x larger actuator gains, and the paper's reward has no effort term). Two DAgger rounds:
  # the one-round clone of this teacher is unstable on ode itself
  ddpg-loweffort@ode: {train: {agent: ddpg, plant: ode, steps: 200000, seeds: [0, 1, 2], set:
             {threads: 1, bc_teacher: lqg, bc_model: ode, bc_teacher_options: {effort_weight: 1.0e-5}, bc_epochs: 0,
              bc_dagger_rounds: 2, bc_ridge: 1.0e-6, actor_trainable: last, lr_actor: 3.0e-6, select: final, eval_every_steps: 0,
              eval_plant: ode}}}
  td3@fir: {train: {agent: td3, plant: fir, steps: 200000, seeds: [0, 1, 2], set: *fir}}
  td3@ode: {train: {agent: td3, plant: ode, steps: 200000, seeds: [0, 1, 2], set: *ode}}
  td3@ode-corrected: {train: {agent: td3, plant: ode-corrected, steps: 200000, seeds: [0, 1, 2], set: *odec}}

grids:
  # TD3 (td3@*, defined above) is left out of the grid for the 2-core budget: add it here to run it
  - controllers: [none, ddpg@fir, ddpg@ode, ddpg@ode-corrected, ddpg-sc@fir, ddpg-sc@ode-corrected,
                  ddpg-loweffort@ode]
    plants: [rig]
    scenarios: [sim1, exp2, exp3, "tones:55"]
    seeds: [0]
  - controllers: [ddpg@fir, ddpg@ode, ddpg@ode-corrected, ddpg-sc@fir, ddpg-sc@ode-corrected, ddpg-loweffort@ode]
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
