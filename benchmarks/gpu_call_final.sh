# The last device call of session 2 (about 13 min of device time left): the figures that resolve
# the most issues per second, cheapest and surest first, each under its own timeout:
#   sim throughput (issue 4), train step small + 7b, ours vs PyTorch+peft (issues 7, 10),
#   evaluator episodes/min with the small policy (issue 8).
source benchmarks/gpu_setup.sh
OUT=${OUT:-/tmp/final_out}; mkdir -p "$OUT"
T=benchmarks/train_step.py
BUDGET=${BUDGET:-585}
export XLA_PYTHON_CLIENT_MEM_FRACTION=0.92
FILTER='FutureWarning|DeprecationWarning|warnings.warn|^\s*$'
cap() { local left=$((BUDGET - SECONDS)); echo $(( $1 < left ? $1 : left )); }

stage() {  # stage NAME CAP_SECONDS ARGS...: one train_step row unless the budget is spent
  local name=$1 lim; lim=$(cap "$2"); shift 2
  if [ "$lim" -lt 30 ]; then echo "== $name: skipped"; return; fi
  echo "== $name (limit ${lim}s, t=${SECONDS}s)"
  timeout -k 5 "$lim" python $T "$@" --out="$OUT/train_$name.json" 2>&1 | grep -Ev "$FILTER" | tail -6
  local rc=${PIPESTATUS[0]}
  [ "$rc" != 0 ] && echo "== $name: exit $rc (124 = timeout)"
  [ -f "$OUT/train_$name.json" ] || echo "{\"impl\": \"${name%%_*}\", \"size\": \"${name#*_}\", \"error\": \"no row: exit $rc\"}" > "$OUT/train_$name.json"
}

lim=$(cap 80); echo "== sim (limit ${lim}s, t=${SECONDS}s)"
timeout -k 5 $lim python benchmarks/sim.py --platform gpu --n 1024 4096 --c_n 64 --steps 20 \
  --out "$OUT/sim_gpu.json" > "$OUT/sim_gpu.log" 2>&1; echo "sim rc=$?"; grep -v "^{" "$OUT/sim_gpu.log" | grep -Ev "$FILTER" | tail -7
stage jax_small 70 --impl=jax --size=small --batch=8 --steps=20 --warmup=3
stage jax_7b 220 --impl=jax --size=7b --batch=8 --steps=10 --warmup=2
stage torch_7b 120 --impl=torch --size=7b --batch=8 --steps=10 --warmup=2
python $T --table "$OUT"/train_*.json --out="$OUT/summary_train_step.json" 2>&1 | grep -Ev "$FILTER" | tail -12
lim=$(cap 200); echo "== eval (limit ${lim}s, t=${SECONDS}s)"
[ "$lim" -ge 40 ] && timeout -k 5 $lim python benchmarks/eval.py --platform gpu --num_envs 64 256 1024 \
  --ensemblers adahorizon --out "$OUT/eval_gpu.json" > "$OUT/eval_gpu.log" 2>&1; echo "eval rc=$?"
grep -Ev "$FILTER" "$OUT/eval_gpu.log" 2>/dev/null | grep -v "^{" | tail -6
echo "== total ${SECONDS}s"
