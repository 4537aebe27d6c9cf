# The measurements session 2 could not make (its device time ran out), as one call of ~6 min:
#   1. benchmarks/sim.py on the GPU at N = 1, 64, 4096 (N = 1024 is in RESULTS.md): issue 4;
#   2. the 7B latency without XLA command buffers, with cuDNN attention and fp8, against the
#      default fused layout in the same process: issue 10's next step.
# Issue 8's sweep is its own call: benchmarks/gpu_call_sim.sh.
source benchmarks/gpu_setup.sh
OUT=${OUT:-/tmp/next_out}; mkdir -p "$OUT"
FILTER='FutureWarning|DeprecationWarning|warnings.warn|^\s*$'
timeout -k 5 200 python benchmarks/sim.py --platform gpu --n 1 64 4096 --c_n 1 64 --steps 20 \
  --out "$OUT/sim_gpu.json" > "$OUT/sim_gpu.log" 2>&1; echo "sim rc=$?"
grep -v "^{" "$OUT/sim_gpu.log" | grep -Ev "$FILTER" | tail -8
export XLA_PYTHON_CLIENT_MEM_FRACTION=0.9
timeout -k 5 200 python benchmarks/policy_latency.py --size=7b --batches=1 --iters=50 \
  --variants=fused-nocb,fused,fp8-cudnn-nocb,fused-cudnn-nocb --time-budget=150 \
  --out="$OUT/latency_nocb.json" > "$OUT/latency_nocb.log" 2>&1; echo "latency rc=$?"
grep -Ev "$FILTER" "$OUT/latency_nocb.log" | grep -v "^{" | tail -8
python - "$OUT/latency_nocb.json" <<'PY'
import json, sys
for r in json.load(open(sys.argv[1]))["rows"]:
    print(r.get("impl"), r.get("median_ms"), r.get("dispatch_ms"), r.get("hlo"), r.get("error", ""))
PY
