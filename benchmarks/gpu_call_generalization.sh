# Device call for issue 39 (one H100/H200, under 10 min): the generalization ablation of the CPU
# default's recipe (configs/sim.py:cpu: its model, 56 px, its steps), trained on the GPU (the same
# learning in minutes) by learning_sweep processes side by side, one or two variants each; every
# variant judged on VALIDATION seeds only (never the evaluation seeds), the same episodes for all:
# the in-distribution suite with its blind control, ood_env (new looks) and ood_tasks (unseen
# tasks), $EP episodes a task. Each process writes its JSON after every variant and suite; the
# logs come back as one tar; the tables are printed last.
#   carry: .wheels (benchmarks/fetch_wheels.sh)
#   VARIANTS: the processes' variant lists, separated by '|'; S the seconds of each process;
#   SAVE=name tars that variant's run folder (last checkpoint) to $OUT.
#   The auxiliary object-position loss (training/aux_object.py) is one override, e.g.
#   VARIANTS="base: | aux: train.aux_object_weight=0.5 | aux6: train.aux_object_weight=0.5 train.aux_object_dims=6"
#   (it records object_pos while collecting: that variant collects its own copy of the same episodes).
source benchmarks/gpu_setup.sh
export XLA_PYTHON_CLIENT_PREALLOCATE=false XLA_PYTHON_CLIENT_MEM_FRACTION=${MEM:-0.15} PYTHONUNBUFFERED=1
S=${S:-520}; EP=${EP:-12}
VARIANTS=${VARIANTS:-"base: | look: collect.appearance=train_half | look_aug: collect.appearance=train_half data.augment=True"}
i=0
IFS='|' read -ra PROCS <<< "$VARIANTS"
for V in "${PROCS[@]}"; do
  i=$((i + 1))
  mkdir -p "$OUT/p$i"
  timeout $((S + 15)) python benchmarks/learning_sweep.py --out "$OUT/p$i" --work /tmp/gen_p$i --base cpu \
    --episodes 46 --val_episodes 3 --eval_episodes $EP --eval_num_envs 72 --num_envs 48 --total_s $S \
    --backend cpu --eval_suites real,ood_env,ood_tasks --blind ${SAVE:+--save_run $SAVE} \
    --variants "$V" > "/tmp/gen_p$i.log" 2>&1 &
done
wait
(cd /tmp && tar czf "$OUT/logs.tar.gz" gen_p*.log)
for f in /tmp/gen_p*.log; do sed -n '/==== learning_sweep/,$p' "$f"; grep -E "Traceback|Error:" "$f" | grep -vi warn | head -3; done
