# Device call for issue 16 (one H100, about 8 min): two processes share the GPU.
#  A: the CPU default (configs/sim.py:cpu: its model, 56 px, its six tasks) and variants, trained on the
#     GPU (the same learning, minutes instead of hours), judged on held-out episodes and
#     validation seeds only;
#  B: the `small` model recipe (configs/sim.py:gpu, 112 px): collect, train with held-out
#     validation and a closed-loop curve, then the final evaluation on the EVALUATION seeds.
# Each writes its JSON after every variant; the tables are printed last.
#   carry: .wheels (benchmarks/fetch_wheels.sh)
source benchmarks/gpu_setup.sh
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
mkdir -p "$OUT/cpu" "$OUT/gpu"
A_VARIANTS=${A_VARIANTS:-"default: ; \
lr2e3: optim.lr=2e-3 optim.warmup_steps=100 ; \
steps8k: train.steps=8000 optim.total_steps=8000 ; \
bs32: train.batch_size=32 ; \
aug: data.augment=True"}
B_VARIANTS=${B_VARIANTS:-"small: model.overrides.use_proprio=True train.steps=4000 optim.total_steps=4000 train.time_budget_s=170 train.eval_every=1000 train.eval_episodes=2"}
timeout 470 python benchmarks/learning_sweep.py --out "$OUT/cpu" --work /tmp/lw_cpu --base cpu --episodes 46 \
  --val_episodes 3 --eval_episodes 4 --eval_num_envs 48 --num_envs 48 --total_s 455 \
  --variants "$A_VARIANTS" > "$OUT/a.log" 2>&1 &
timeout 485 python benchmarks/learning_sweep.py --out "$OUT/gpu" --work /tmp/lw_gpu --base gpu --episodes 150 \
  --collect_s 100 --val_episodes 3 --eval_episodes 4 --final_eval_episodes 50 --eval_num_envs 50 --num_envs 50 \
  --total_s 470 --copy_curves --variants "$B_VARIANTS" > "$OUT/b.log" 2>&1 &
wait
grep -v -i "warp" "$OUT/a.log" | tail -12
grep -v -i "warp" "$OUT/b.log" | tail -8
