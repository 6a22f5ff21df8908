#!/usr/bin/env bash
# The one-seed pilot behind README "Pilot results": 100 easy oracle episodes, a TIDAL model and a baseline
# model (privileged motion cue, 3,000 steps each), evaluated on 20 easy episodes per cell. About 50 min on
# 2 CPU cores. Usage: examples/pilot_easy.sh [OUT]   (default outputs/pilot)
set -euo pipefail
export HF_HUB_OFFLINE=1 WANDB_MODE=disabled MUJOCO_GL=egl
B=$(cd "$(dirname "$0")/.." && pwd)/.venv/bin
OUT=$(mkdir -p "${1:-outputs/pilot}" && cd "${1:-outputs/pilot}" && pwd)
COMMON=(--policy.motion_source=privileged --dataset.repo_id=local/pilot --dataset.root="$OUT/data" --steps=3000
        --batch_size=32 --num_workers=1 --save_freq=3000 --log_freq=250 --seed=0 --policy.device=cpu
        --policy.push_to_hub=false --wandb.enable=false)
"$B/python" -m gym_intercept.collect --task easy --episodes 100 --root "$OUT/data" --seed 0
[ -d "$OUT/tidal/checkpoints/last" ] || "$B/lerobot-train" --policy.type=tidal "${COMMON[@]}" --output_dir="$OUT/tidal"
[ -d "$OUT/baseline/checkpoints/last" ] || "$B/lerobot-train" --policy.type=tidal --policy.schedule=open_loop \
  --policy.training_alignment=aligned --policy.flow_time_sampling=uniform --policy.horizon_prefix_weight=1.0 \
  "${COMMON[@]}" --output_dir="$OUT/baseline"
ev() {  # model schedule protocol profile
  local dir="$OUT/eval/$1-$2-$3-$4"
  [ -f "$dir/eval_info.json" ] && return
  rm -rf "$dir"
  "$B/lerobot-eval" --policy.path="$OUT/$1/checkpoints/last/pretrained_model" --policy.device=cpu \
    --policy.schedule="$2" --env.type=intercept --env.task=easy --env.protocol="$3" --env.latency_profile="$4" \
    --env.schedule="$2" --eval.n_episodes=20 --eval.batch_size=2 --seed=1000 --output_dir="$dir"
}
for protocol in paused non_paused; do
  ev tidal tidal $protocol orin; ev tidal replan $protocol orin; ev baseline open_loop $protocol orin; ev baseline replan $protocol orin
done
ev tidal open_loop paused orin
for s in "tidal tidal" "baseline open_loop" "baseline replan"; do ev $s non_paused heavy; done
for f in "$OUT"/eval/*/eval_info.json; do
  python3 -c "import json,sys; o=json.load(open(sys.argv[1]))['overall']; print(sys.argv[1].split('/')[-2], o['pc_success'], o['n_episodes'])" "$f"
done
