#!/usr/bin/env bash
# Meta-World side by side (docs/results.md): the experts' demonstrations (100 per task, the five tasks), then
# per training seed this project (train.py --dataset) and LeRobot's ACT and Diffusion Policy (lerobot-train on
# the same episodes as a LeRobotDataset, backbones from scratch), each 5400 steps of batch 32, one run at a
# time; each evaluated by sample.py's Meta-World rollout on both blocks of unseen configurations, 50 episodes
# a task each.
#     bash lerobot_plugin/venv.sh && bash data/metaworld_setup.sh .venv-lerobot
#     bash data/metaworld_benchmark.sh                       # into runs/metaworld; SEEDS, SYSTEMS, RUNS, VENV
#     SEEDS="0" SYSTEMS="act" ACT_ARGS="..." bash data/metaworld_benchmark.sh   # TBD_ARGS, ACT_ARGS, DIFFUSION_ARGS
# A run whose checkpoint exists is not trained again, an evaluation whose eval_<block>.json exists is not run
# again (lerobot-train refuses an output folder that exists). Run from the repository root.
set -euo pipefail
cd "$(dirname "$0")/.."
venv="${VENV:-.venv-lerobot}"
runs="${RUNS:-runs/metaworld}"
seeds="${SEEDS-0 1 2}"
systems="${SYSTEMS-tbd act diffusion}"
py="$venv/bin/python"
# The baselines' sizes. Their defaults would not finish 5400 steps in about two hours on 2 cores (ACT's 52M
# parameters about 5 s a step, Diffusion Policy's 265M about 6 s: docs/results.md), so both are smaller: ACT
# at dim_model 256 with chunks of 16 actions executing 8 (this project's H_p and H_a, and Diffusion Policy's
# own horizon), Diffusion Policy's U-Net at a quarter of its widths. ACT's ResNet starts untrained (no
# download here); Diffusion Policy's default backbone is untrained already. Diffusion Policy samples with
# DDIM in 10 steps, as its paper's real-robot runs do, instead of LeRobot's default 100 DDPM steps: the
# training is the same, and 10 steps are a tenth of the denoising passes a chunk.
# This project's one departure from its file defaults here: noise on the training states (5% of each dimension's
# range), measured on seeds 0-2 in docs/results.md: a test goal is a state no demonstration had, and the noise
# teaches the neighbouring state bins to mean the same. TBD_ARGS="" trains without it.
TBD_ARGS="${TBD_ARGS-"--state_noise=0.05"}"
act_small="--policy.pretrained_backbone_weights=null --policy.dim_model=256 --policy.dim_feedforward=1024"
ACT_ARGS="${ACT_ARGS-"$act_small --policy.chunk_size=16 --policy.n_action_steps=8"}"
ddim="--policy.noise_scheduler_type=DDIM --policy.num_inference_steps=10"
DIFFUSION_ARGS="${DIFFUSION_ARGS-"--policy.down_dims=[128,256,512] $ddim"}"
mkdir -p "$runs"
if [ ! -f "$runs/demos.npz" ]; then
  "$py" -m data.metaworld --build="$runs/demos.npz"
fi
for s in $seeds; do
  for sys in $systems; do
    out="$runs/${sys}_s$s"
    if [ "$sys" = tbd ]; then
      policy=(--ckpt="$out/ckpt.pt")
    else
      policy=(--lerobot="$out/checkpoints/last/pretrained_model")
    fi
    if [ ! -e "${policy[0]#*=}" ]; then                    # train unless its checkpoint is there
      start=$(date +%s)
      if [ "$sys" = tbd ]; then
        read -r -a extra <<< "$TBD_ARGS"
        "$py" train.py --dataset="$runs/demos.npz" --seed="$s" "${extra[@]}" --out_dir="$out" --eval_episodes=0 \
          > "$out.log" 2>&1
      else
        if [ ! -d "$runs/demos_lerobot" ]; then
          "$py" -c "from data.episodes import to_lerobot
to_lerobot('$runs/demos.npz', '$runs/demos_lerobot', 'local/metaworld')"
        fi
        if [ "$sys" = act ]; then
          read -r -a extra <<< "$ACT_ARGS"
        else
          read -r -a extra <<< "$DIFFUSION_ARGS"
        fi
        "$venv/bin/lerobot-train" --policy.type="$sys" "${extra[@]}" --dataset.repo_id=local/metaworld \
          --dataset.root="$runs/demos_lerobot" --steps=5400 --batch_size=32 --seed="$s" --policy.device=cpu \
          --policy.push_to_hub=false --wandb.enable=false --num_workers=0 --output_dir="$out" --save_freq=5400 \
          --eval_freq=0 --log_freq=100 > "$out.log" 2>&1
      fi
      echo "$sys seed $s: trained in $(( $(date +%s) - start )) s" | tee -a "$runs/times.txt"
    fi
    for split in test test2; do                            # the two blocks of unseen configurations
      json="$out/eval_$split.json"
      if [ ! -f "$json" ]; then
        "$py" sample.py metaworld "${policy[@]}" --split="$split" --json="$json" | tee "$out.$split.log" | tail -n 1
      fi
    done
  done
done
