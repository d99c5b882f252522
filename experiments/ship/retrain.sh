#!/bin/bash
# Retrain the six shipped LQG-clone policies (ddpg, td3, sac, ppo, ddpg-dr, td3-dr) and copy each
# actor into agents/policies/ (ship.py). Every budget is a plant-step count (--steps), never a wall
# clock, so each file is reproducible on CPU from its recorded command. Run from the repository root:
#   bash experiments/ship/retrain.sh        # two trainings at a time, ~9 min each on one core
set -euo pipefail
mkdir -p runs/ship
export OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1
T=".venv/bin/avcbench train"
CLONE="--set threads=1 --set bc_teacher=lqg --set bc_epochs=0 --set actor_trainable=last --set lr_actor=3e-6"
ROBUST=(--set threads=1 --set bc_teacher=lqg --set 'bc_teacher_options={"sensor_noise_v":0.07,"effort_weight":0.3}'
        --set bc_plant=fir --set bc_probe_v=0.2 --set bc_epochs=0 --set actor_trainable=last --set select_plant=perturbed:easy)
$T ppo  --steps 1171456 --plant fir --seed 0 --out runs/ship/ppo-s0.ckpt  $CLONE --quiet --json > runs/ship/ppo.json &
$T ddpg --steps 550016  --plant fir --seed 0 --out runs/ship/ddpg-s0.ckpt $CLONE --quiet --json > runs/ship/ddpg.json
wait
$T sac  --steps 364608  --plant fir --seed 0 --out runs/ship/sac-s0.ckpt  $CLONE --quiet --json > runs/ship/sac.json &
$T td3  --steps 412800  --plant fir --seed 0 --out runs/ship/td3-s0.ckpt  $CLONE --quiet --json > runs/ship/td3.json
wait
$T ddpg --steps 310656  --plant perturbed:easy --seed 0 --out runs/ship/ddpg-dr-s0.ckpt "${ROBUST[@]}" --set lr_actor=1e-5 --quiet --json > runs/ship/ddpg-dr.json &
$T td3  --steps 100032  --plant perturbed:easy --seed 0 --out runs/ship/td3-dr-s0.ckpt  "${ROBUST[@]}" --set lr_actor=3e-6 --quiet --json > runs/ship/td3-dr.json
wait
.venv/bin/python experiments/ship/ship.py
