#!/usr/bin/env bash
# The generic GPU call: the stages named on the command line, in that order, each under its own
# timeout (seconds, overridable: PROFILE_S=... RECIPE_S=... TRAIN_S=...), all writing under $OUT as
# they go. It replaces the one-off gpu_call_*.sh scripts of earlier sessions (their stages are
# below; gpu_call_generalization.sh and gpu_call_serving.sh, process groups sharing one card, stay).
#
#   bash benchmarks/gpu_run.sh profile render    # device call 1 (carry: .wheels), ~6.5 min
#   bash benchmarks/gpu_run.sh recipe            # device call 2 (carry: .wheels), ~9 min (one call is <= 10 min)
#   bash benchmarks/gpu_run.sh train simbench eval   # train step, sim and evaluator throughput, ~8.5 min
#   QUICK=1 OUT=/tmp/g bash benchmarks/gpu_run.sh profile recipe render   # CPU rehearsal, tiny sizes
#
# Stages:
#   profile  benchmarks/gpu_sim_profile.py: the control step by stage (render, IK, success, control,
#            physics variants checked by expert success + MJX vs MuJoCo C, the one rollout program),
#            N 4096 1024, 64 and 128 px                           -> $OUT/gpu_sim_profile.json (+ .log)
#   recipe   benchmarks/gpu_recipe.py (extra arguments in RECIPE_ARGS): collect on MJX, train `small` from device-resident memory, evaluate 960
#            episodes on MJX in one program, train-step steps/s and bf16 fraction -> $OUT/recipe.json
#   physics  benchmarks/gpu_sim_profile.py --stages physics: the physics variants alone (solver and
#            line-search iterations, substeps, contact pairs), each timed at N=4096 and checked by
#            the expert's success and MJX vs MuJoCo C (PHYSICS_S, 3x the stage's own budget)
#   render   benchmarks/sim.py --stages render: the CPU renderer (new vs prev vs mjx.ray), one core
#                                                                  -> $OUT/sim_render.json
#   train    benchmarks/train_step.py: ours at small and 7b, PyTorch + peft at 7b, one process a row
#            (was gpu_call_train.sh)                 -> $OUT/train_*.json, $OUT/summary_train_step.json
#   simbench benchmarks/sim.py: MJX and MuJoCo C env throughput (was gpu_call_next.sh 1) -> $OUT/sim_gpu.json
#   eval     benchmarks/eval.py: evaluator episodes/min, random small policy (was gpu_call_final.sh)
#                                                                  -> $OUT/eval_gpu.json
#   latency  benchmarks/policy_latency.py: the 7B policy call in the serving layouts at batch 1
#            (was gpu_call_latency.sh 1)                           -> $OUT/latency.json
# The persistent XLA cache lives in the repo's .xla_cache (git-ignored) unless EVLA_JAX_CACHE says
# otherwise: a second stage reuses the first's compiles, and it comes back as $OUT/xla_cache.tgz
# (when under 28 MB: with the 34 MB of wheels, a carry holds 64 MiB) so that the next call can carry it (run's carry: [".wheels", ".xla_cache"],
# after `mkdir -p .xla_cache && tar -xzf <files_at>/xla_cache.tgz -C .xla_cache` here). Its entries
# are keyed by the program, the jax version and the card, so a changed program simply misses.
set -u
cd "$(dirname "$0")/.."
export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH}  # evla_jax, configs, benchmarks of this checkout
OUT=${OUT:-/tmp/gpu_run_out}; mkdir -p "$OUT"
QUICK=${QUICK:-0}
if [ "$QUICK" = 1 ]; then
  export JAX_PLATFORMS=cpu; Q=--quick; P=cpu
  PROFILE_S=${PROFILE_S:-170}; RECIPE_S=${RECIPE_S:-400}; RENDER_S=${RENDER_S:-170}; PHYSICS_S=${PHYSICS_S:-170}
  TRAIN_S=${TRAIN_S:-240}; SIMBENCH_S=${SIMBENCH_S:-240}; EVAL_S=${EVAL_S:-240}; LATENCY_S=${LATENCY_S:-240}
  SIZE_A=debug; SIZE_B=debug; N=(--quick --stages mjx cpu); ENVS=(--num_envs 2); LVAR=fused; TORCH=; TS=2; TW=1; LI=3
else
  source benchmarks/gpu_setup.sh
  export XLA_PYTHON_CLIENT_PREALLOCATE=false
  Q=; P=gpu
  PROFILE_S=${PROFILE_S:-330}; RECIPE_S=${RECIPE_S:-540}; RENDER_S=${RENDER_S:-90}; PHYSICS_S=${PHYSICS_S:-320}
  TRAIN_S=${TRAIN_S:-420}; SIMBENCH_S=${SIMBENCH_S:-120}; EVAL_S=${EVAL_S:-200}; LATENCY_S=${LATENCY_S:-345}
  SIZE_A=small; SIZE_B=7b; N=(--n 1 64 1024 4096 --steps 20 --stages compile mjx cpu); ENVS=(--num_envs 64 256 1024); LVAR=fused,int8,int4; TS=20; TW=3; LI=50
  TORCH=1
  export EVLA_JAX_CACHE=${EVLA_JAX_CACHE:-$PWD/.xla_cache}
  mkdir -p "$EVLA_JAX_CACHE"; echo "xla cache $EVLA_JAX_CACHE: $(find "$EVLA_JAX_CACHE" -type f | wc -l) entries carried"
fi
export PYTHONUNBUFFERED=1
FILTER='warp|FutureWarning|DeprecationWarning|warnings.warn|^\{'
train_rows() {  # the train stage: one train_step.py process a row (two memory pools never share the card)
  local T=benchmarks/train_step.py
  python $T --impl=jax --size=$SIZE_A --batch=8 --steps=$TS --warmup=$TW --out="$OUT/train_jax_$SIZE_A.json"
  [ "$QUICK" = 1 ] || python $T --impl=jax --size=$SIZE_B --batch=8 --steps=10 --warmup=2 --out="$OUT/train_jax_$SIZE_B.json"
  [ -n "$TORCH" ] && python $T --impl=torch --size=$SIZE_B --batch=8 --steps=10 --warmup=2 --out="$OUT/train_torch_$SIZE_B.json"
  python $T --table "$OUT"/train_*.json --out="$OUT/summary_train_step.json"
}
[ $# -gt 0 ] || set -- profile render
for st in "$@"; do
  t0=$SECONDS
  case $st in
    profile) lim=$PROFILE_S; cmd=(python benchmarks/gpu_sim_profile.py --platform $P $Q --out "$OUT/gpu_sim_profile.json");;
    recipe)  lim=$RECIPE_S;  cmd=(python benchmarks/gpu_recipe.py --platform $P $Q --out "$OUT/recipe.json" --work /tmp/evla_recipe ${RECIPE_ARGS:-});;
    physics) lim=$PHYSICS_S; cmd=(python benchmarks/gpu_sim_profile.py --platform $P $Q --stages physics --budget_scale 3 --out "$OUT/gpu_sim_physics.json");;
    render)  lim=$RENDER_S;  cmd=(python benchmarks/sim.py --platform $P --stages render --sizes 64 128 --out "$OUT/sim_render.json");;
    train)   lim=$TRAIN_S;   export OUT QUICK SIZE_A SIZE_B TORCH TS TW
             cmd=(bash -c "set -u; $(declare -f train_rows); train_rows"); desc="train_rows (benchmarks/train_step.py, a process a row)";;
    simbench) lim=$SIMBENCH_S; cmd=(python benchmarks/sim.py --platform $P "${N[@]}" --out "$OUT/sim_gpu.json");;
    eval)    lim=$EVAL_S;    cmd=(python benchmarks/eval.py --platform $P "${ENVS[@]}" --ensemblers adahorizon --out "$OUT/eval_gpu.json");;
    latency) lim=$LATENCY_S; cmd=(env XLA_PYTHON_CLIENT_MEM_FRACTION=0.9 python benchmarks/policy_latency.py --size=$SIZE_B --variants=$LVAR --batches=1
                                  --iters=$LI --time-budget=$((LATENCY_S - 45)) --out="$OUT/latency.json");;
    *) echo "unknown stage $st: use profile, recipe, physics, render, train, simbench, eval, latency"; continue;;
  esac
  echo "== $st (limit ${lim}s, t=${SECONDS}s): ${desc:-${cmd[*]}}"; desc=
  timeout -k 10 "$lim" "${cmd[@]}" > "$OUT/$st.log" 2>&1
  rc=$?
  grep -Ev "$FILTER" "$OUT/$st.log" | tail -22
  echo "== $st: rc=$rc (124 = its limit) in $((SECONDS - t0))s"
done
if [ "$QUICK" != 1 ] && [ -d "$EVLA_JAX_CACHE" ]; then
  size=$(du -sm "$EVLA_JAX_CACHE" | cut -f1)
  if [ "$size" -le 28 ]; then tar -czf "$OUT/xla_cache.tgz" -C "$EVLA_JAX_CACHE" .; fi
  echo "xla_cache: ${size} MB ($([ "$size" -le 28 ] && echo "returned as \$OUT/xla_cache.tgz" || echo "too big to return"))"
fi
echo "== total ${SECONDS}s"
