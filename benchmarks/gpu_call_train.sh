# Device call (issues 7 and 10): train-step time / samples/s / MFU / peak memory on one H100,
# ours (JAX) at small and 7b, then PyTorch + peft LoRA at 7b (and small if time is left), each in
# its own process (the two memory pools never share the card), each under its own timeout and
# inside a ~530 s total budget. Rows: $OUT/train_*.json; merged table + JSON at the end.
#   bash benchmarks/gpu_call_train.sh        (carry .wheels: ml-collections, peft, accelerate)
source benchmarks/gpu_setup.sh  # not in a pipe: its exports must reach this shell
OUT=${OUT:-/tmp/train_out}
mkdir -p "$OUT"
T=benchmarks/train_step.py
BUDGET=${BUDGET:-530}
# JAX runs alone on the card (the PyTorch stage is a later process, JAX on the CPU there).
export XLA_PYTHON_CLIENT_MEM_FRACTION=0.92
FILTER='FutureWarning|DeprecationWarning|warnings.warn|^\s*$'

stage() {  # stage NAME CAP_SECONDS ARGS...: run one row unless the budget is spent
  local name=$1 cap=$2; shift 2
  local left=$((BUDGET - SECONDS))
  local lim=$((cap < left ? cap : left))
  if [ "$lim" -lt 30 ]; then echo "== $name: skipped (${left}s of budget left)"; return; fi
  echo "== $name (limit ${lim}s, t=${SECONDS}s)"
  timeout -k 5 "$lim" python $T "$@" --out="$OUT/train_$name.json" 2>&1 | grep -Ev "$FILTER" | tail -14
  local rc=${PIPESTATUS[0]}
  [ "$rc" = 124 ] && echo "== $name: TIMEOUT after ${lim}s"
  [ "$rc" != 0 ] && [ "$rc" != 124 ] && echo "== $name: exit $rc"
  [ -f "$OUT/train_$name.json" ] || echo "{\"impl\": \"${name%%_*}\", \"size\": \"${name#*_}\", \"error\": \"no row: exit $rc (124 = timeout after ${lim}s)\"}" > "$OUT/train_$name.json"
  nvidia-smi --query-gpu=memory.used --format=csv,noheader 2>/dev/null | sed "s/^/   gpu memory after $name: /"
}

stage jax_small 90 --impl=jax --size=small --batch=8 --steps=20 --warmup=3
stage jax_7b 250 --impl=jax --size=7b --batch=8 --steps=10 --warmup=2
stage torch_7b 130 --impl=torch --size=7b --batch=8 --steps=10 --warmup=2
stage torch_small 60 --impl=torch --size=small --batch=8 --steps=20 --warmup=3
echo "== total ${SECONDS}s"
python $T --table "$OUT"/train_*.json --out="$OUT/summary_train_step.json" 2>&1 | grep -Ev "$FILTER"
mkdir -p benchmarks/results && cp "$OUT/summary_train_step.json" benchmarks/results/train_step_gpu.json 2>/dev/null
