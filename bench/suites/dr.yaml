# Issue 8, part 2: robust training. DDPG and TD3 with one recipe and one budget, trained on the
# nominal `fir` or with domain randomisation over `perturbed:easy` (a new member per batch row at
# every reset), 3 training seeds each; scored on nominal `fir` (the cost of robustness) and on the
# robustness suite's members 0..31 of each tier (the gain). The recipe is the one `ddpg-dr` shipped
# with (agents/policies/README.md): the robust LQG's least-squares clone, then RL on the output layer
# only. The two arms differ only in the training plant; every run keeps its final weights
# (`select: final`: no checkpoint selection, so no evaluation leaks into training).
#   avcbench bench dr            (resumable; the 12 trainings are cached under OUT/checkpoints)
description: >-
  Robust training (issue 8, part 2): DDPG and TD3, one recipe and 200,000 plant-steps each, trained on
  nominal `fir` (`*@fir`) or with domain randomisation over `perturbed:easy` (`*@easy`), 3 training
  seeds each (rows pool the seeds' members), 10 s scored after 2 s under sim1; `ddpg` and `ddpg-dr`
  are the shipped policies, for reference.

require_all: false

evaluation: {seconds: 10, warmup: 2, model: fir}

define:
  ddpg@fir:
    train: &ddpg {agent: ddpg, plant: fir, steps: 200000, seeds: [0, 1, 2],
                  set: &recipe {threads: 1, bc_teacher: lqg, bc_teacher_options: {sensor_noise_v: 0.07, effort_weight: 0.3},
                                bc_plant: fir, bc_probe_v: 0.2, bc_epochs: 0, actor_trainable: last,
                                lr_actor: 3.0e-6, select: final, eval_every_steps: 0}}
  ddpg@easy:
    train: {agent: ddpg, plant: "perturbed:easy", steps: 200000, seeds: [0, 1, 2], set: *recipe}
  td3@fir:
    train: {agent: td3, plant: fir, steps: 200000, seeds: [0, 1, 2], set: *recipe}
  td3@easy:
    train: {agent: td3, plant: "perturbed:easy", steps: 200000, seeds: [0, 1, 2], set: *recipe}

grids:
  - controllers: &controllers [none, ddpg, ddpg-dr, ddpg@fir, ddpg@easy, td3@fir, td3@easy]
    plants: [fir]
    scenarios: [sim1]
    seeds: [0]
  - controllers: *controllers
    plants:
      - {perturbed: easy, members: 32, first: 0, batch: true}
      - {perturbed: medium, members: 32, first: 0, batch: true}
      - {perturbed: hard, members: 32, first: 0, batch: true}
    scenarios: [sim1]

leaderboard:
  title: "Robust training: domain randomisation against nominal training (suite dr)"
  page: dr.md
  results: dr.json
  figures: figures
  study: robustness
