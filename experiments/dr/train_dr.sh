#!/bin/bash
# ddpg-dr / td3-dr: robust LQG teacher cloned on fir, then DR fine-tuning on perturbed:easy, robust selection
AGENT=$1; SEED=${2:-0}
.venv/bin/avcbench train $AGENT --plant perturbed:easy --seed $SEED --out runs/dr/$AGENT-dr-s$SEED.ckpt --max-minutes 4 \
  --set threads=1 --set bc_teacher=lqg --set 'bc_teacher_options={"sensor_noise_v":0.07,"effort_weight":0.3}' \
  --set bc_plant=fir --set bc_probe_v=0.2 --set bc_epochs=0 --set actor_trainable=last --set lr_actor=1e-5 \
  --set select_plant=perturbed:easy --quiet --json
