#!/usr/bin/env bash
# The plugin's benchmark: the same 2000 toy episodes trained by lerobot-train (--policy.type=tbd_vla) and by
# train.py --dataset, each for the project's file budget (5400 steps of batch 32), per training seed; then
# both evaluated in Reach2D on the held-out seeds 0-199 and 10000-10199 (the LeRobot checkpoint through its
# saved processors and select_action, lerobot_plugin/evaluate.py; train.py's by its own final evaluation).
#     bash lerobot_plugin/venv.sh && bash lerobot_plugin/benchmark.sh            # seeds 0 1 2 into runs/lerobot
#     SEEDS="0" RUNS=/tmp/lr bash lerobot_plugin/benchmark.sh                     # one seed elsewhere
# lerobot-train refuses an output folder that exists: delete $RUNS to run again. Run from the repository root.
set -euo pipefail
cd "$(dirname "$0")/.."
venv="${VENV:-.venv-lerobot}"
runs="${RUNS:-runs/lerobot}"
seeds="${SEEDS-0 1 2}"
py="$venv/bin/python"
mkdir -p "$runs"
if [ ! -f "$runs/demos.npz" ]; then
  "$py" -c "from data.episodes import build_reach2d; build_reach2d('$runs/demos.npz', episodes=2000)"
fi
if [ ! -d "$runs/demos_lerobot" ]; then
  "$py" -c "from data.episodes import to_lerobot; to_lerobot('$runs/demos.npz', '$runs/demos_lerobot', 'local/demos')"
fi
for s in $seeds; do
  out="$runs/lerobot_s$s"
  start=$(date +%s)
  "$venv/bin/lerobot-train" --policy.type=tbd_vla --dataset.repo_id=local/demos --dataset.root="$runs/demos_lerobot" \
    --steps=5400 --batch_size=32 --seed="$s" --policy.device=cpu --policy.push_to_hub=false --wandb.enable=false \
    --num_workers=0 --output_dir="$out" --save_freq=5400 --eval_freq=0 --log_freq=600 > "$runs/lerobot_s$s.log" 2>&1
  echo "lerobot-train seed $s: $(( $(date +%s) - start )) s" | tee -a "$runs/times.txt"
  for off in 0 10000; do
    "$py" lerobot_plugin/evaluate.py --path="$out/checkpoints/last/pretrained_model" --seed_offset=$off \
      --json_out="$runs/lerobot_s${s}_eval$off.json" | tail -n 1
  done
  start=$(date +%s)
  "$py" train.py --dataset="$runs/demos.npz" --seed="$s" --out_dir="$runs/train_s$s" > "$runs/train_s$s.log" 2>&1
  echo "train.py seed $s: $(( $(date +%s) - start )) s" | tee -a "$runs/times.txt"
  grep "^eval" "$runs/train_s$s.log"
done
