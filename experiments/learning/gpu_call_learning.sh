# Device call for issue 16 (one H100/H200, under 10 min): two processes share the GPU.
#  A: the CPU default (configs/sim.py:cpu: its model, 56 px, its six tasks) and variants, trained on the
#     GPU (the same learning, minutes instead of hours), judged on held-out episodes and
#     validation seeds only;
#  B: the `small` model recipe (configs/sim.py:gpu, 112 px): collect, train with held-out
#     validation and a closed-loop curve, then the final evaluation on the EVALUATION seeds.
# Evaluations use the MuJoCo C twin with the policy on the GPU (--backend cpu): MJX compiles once per
# task (~90 s each on an H200), which stalled the first call of 2026-12-17 for its whole length.
# Each writes its JSON after every variant; training logs a line every 30 s; the tables are printed last.
#   carry: .wheels (benchmarks/fetch_wheels.sh)
source benchmarks/gpu_setup.sh
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
mkdir -p "$OUT/cpu" "$OUT/gpu"
A_S=${A_S:-500}; B_S=${B_S:-540}
# the default (since 2026-12-18: expert v2, words, x/y proprio noise, first 8 frames x3, lr 5e-4,
# 4,400 steps: 98 of 144 validation episodes on the CPU, docs/learning.md 2.9) and it at 10,000 steps
A_VARIANTS=${A_VARIANTS:-"default: train.time_budget_s=150 ; \
default_10k: train.steps=10000 optim.total_steps=10000 train.time_budget_s=200"}
B_VARIANTS=${B_VARIANTS:-"small: train.steps=6000 optim.total_steps=6000 train.time_budget_s=190 train.eval_every=1500 train.eval_episodes=2"}
[ "$A_S" -gt 0 ] && timeout $((A_S + 10)) python benchmarks/learning_sweep.py --out "$OUT/cpu" --work /tmp/lw_cpu --base cpu --episodes 46 \
  --val_episodes 3 --eval_episodes ${A_EVAL:-12} --eval_num_envs 72 --num_envs 48 --total_s $A_S --backend cpu \
  --variants "$A_VARIANTS" > "$OUT/a.log" 2>&1 &
[ "$B_S" -gt 0 ] && timeout $((B_S + 10)) python benchmarks/learning_sweep.py --out "$OUT/gpu" --work /tmp/lw_gpu --base gpu --episodes 150 \
  --collect_s 100 --val_episodes 3 --eval_episodes 2 --final_eval_episodes ${B_FINAL:-50} --eval_num_envs 50 --num_envs 50 \
  --total_s $B_S --backend cpu --copy_curves --variants "$B_VARIANTS" > "$OUT/b.log" 2>&1 &
wait
# does the GPU-trained `small` policy read its image? (docs/learning.md 2.5: the CPU default does not)
[ -d /tmp/lw_gpu/small/checkpoints ] && [ $SECONDS -lt 560 ] && timeout $((590 - SECONDS)) python experiments/image/image_probe.py --checkpoint /tmp/lw_gpu/small \
  --tasks pick_block_away,stack_block_on_block2 --episodes 32 --features 0 --out "$OUT/gpu/image_probe.json" 2>&1 | grep "^step"
[ -f "$OUT/a.log" ] && grep -v -i "warp" "$OUT/a.log" | grep -v "^\[.*\] val at" | tail -14
[ -f "$OUT/b.log" ] && grep -v -i "warp" "$OUT/b.log" | grep -v "^\[.*\] val at" | tail -14
