#!/bin/bash
# The tuning runs of the quick preset's learned cue: train one model with the quick recipe, evaluate it on
# VALIDATION episode seeds (reproduction/seeds.py: 500000 + i), never on test seeds. Run from the repo root:
#   bash docs/results/quick_tuning/train_and_validate.sh NAME DATASET_ROOT STEPS [extra --policy.* flags]
# The quick run's dataset is <quick run>/data/mixed (python -m reproduction --preset quick --stages collect).
set -e
name=$1; root=$2; steps=$3; shift 3
out=${TUNING:-outputs/tuning}/$name; mkdir -p "$out"
export MUJOCO_GL=egl OMP_NUM_THREADS=1
B=.venv/bin
if [ ! -e "$out/train/checkpoints/last" ]; then
  rm -rf "$out/train"
  $B/lerobot-train --policy.type=tidal --policy.backbone_dim=64 --policy.backbone_layers=2 --policy.dim_model=64 \
    --policy.n_head_layers=2 --policy.dim_feedforward=192 --policy.optimizer_lr=1e-3 --policy.scheduler_warmup_steps=100 \
    "$@" --dataset.repo_id=local/x --dataset.root="$root" --steps="$steps" --batch_size=24 --num_workers=2 \
    --save_freq="$steps" --log_freq=150 --seed=0 --policy.device=cpu --policy.push_to_hub=false --wandb.enable=false \
    --output_dir="$out/train" > "$out/train.log" 2>&1
fi
OMP_NUM_THREADS=2 $B/lerobot-eval --policy.path="$out/train/checkpoints/last/pretrained_model" --policy.device=cpu \
  --env.type=intercept --env.task=easy --env.image_size=32 --eval.n_episodes=30 --eval.batch_size=1 \
  --seed=500000 --output_dir="$out/eval-easy" > "$out/eval-easy.log" 2>&1
python3 -c "import json; print('$name', json.load(open('$out/eval-easy/eval_info.json'))['overall']['pc_success'])"
