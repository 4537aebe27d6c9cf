# One device call (one H100, <= 540 s of stages): issue 23's serving layouts, measured one by one.
#   1. JAX (own process): random 7B weights of sane scale, exported once in the HF layout; at batch 1
#      fused, fused-nocb, int8, int8-nocb, int4, then fp8 if the stage's time budget allows
#      (models/inference.py; -nocb: compiled without XLA's command buffers, a per-compile option,
#      the same arrays; each row's hlo.command_buffer count says whether it took); fused-nocb and
#      int4 profiled (int4: whether the group dequantization fused into the GEMMs); every
#      variant's outputs saved for parity after it runs.
#   2. PyTorch bf16 reference (own process, the same exported weights): batch 1, then the parity
#      (KL over the 256 bins, ids, continuous rel. error) of every JAX variant vs torch bf16 / fp32.
#   3. fused and int8 drawn directly in their layout (no bf16 model in the process) under a
#      CAP_GIB memory cap (XLA_PYTHON_CLIENT_MEM_FRACTION, preallocated): a 24 GB card's serving
#      peak, one process per layout.
#   4. benchmarks/serving_table.py joins 1-3 into $OUT/serving_layouts.json (the table export's
#      --serving-layout=auto reads once it is copied to benchmarks/results/) and prints it.
# Every stage writes its JSON / log to $OUT as it goes and has its own timeout.
#
# CPU rehearsal of the whole call (what was run before handing it over; debug model, minutes):
#   REHEARSAL=1 SIZE=debug OUT=/tmp/rehearsal T_JAX=900 T_TORCH=300 T_DIRECT=300 \
#     nice -n 19 bash benchmarks/gpu_call_latency2.sh
set -u
SIZE=${SIZE:-7b}; CAP_GIB=${CAP_GIB:-20}
T_JAX=${T_JAX:-270}; T_TORCH=${T_TORCH:-110}; T_DIRECT=${T_DIRECT:-60}
OUT=${OUT:-/tmp/latency2_out}; mkdir -p "$OUT"
L=benchmarks/policy_latency.py
FILTER='FutureWarning|DeprecationWarning|UserWarning|warnings.warn|^\s*$|^\{'
T0=$(date +%s); stamp() { echo "--- $1 at +$(( $(date +%s) - T0 )) s"; }
if [ "${REHEARSAL:-0}" = 1 ]; then
  export PYTHONPATH=$PWD JAX_PLATFORMS=cpu; AGAINST=torch_fp32_cpu; ITERS=5; FRACTION=""
else
  source benchmarks/gpu_setup.sh
  AGAINST=torch_bf16; ITERS=50
  TOTAL_MIB=$(nvidia-smi --query-gpu=memory.total --format=csv,noheader,nounits | head -1)
  FRACTION=$(python -c "print(f'{min(0.95, $CAP_GIB * 1024 / $TOTAL_MIB):.4f}')")
fi
D=/dev/shm; [ "$(df --output=avail -k /dev/shm | tail -1)" -gt 20000000 ] || D=/tmp
echo "size $SIZE, weights folder $D, cap $CAP_GIB GiB = fraction ${FRACTION:-none}, parity against $AGAINST"

stamp "1. jax layouts"
XLA_PYTHON_CLIENT_MEM_FRACTION=0.9 timeout -k 5 "$T_JAX" python $L --size="$SIZE" --batches=1 --iters=$ITERS \
  --variants=fused,fused-nocb,int8,int8-nocb,int4,fp8 --time-budget=$(( T_JAX - 60 )) \
  --export-hf="$D/hf_$SIZE" --parity-out="$OUT/parity_jax.npz" --profile="$OUT" --profile-variants=fused-nocb,int4 \
  --out="$OUT/latency_jax.json" > "$OUT/latency_jax.log" 2>&1; echo "jax rc=$?"
grep -Ev "$FILTER" "$OUT/latency_jax.log" | tail -14

stamp "2. torch reference + parity"
timeout -k 5 "$T_TORCH" python $L --size="$SIZE" --torch-from="$D/hf_$SIZE" --batches=1 --iters=$ITERS \
  --parity-in="$OUT/parity_jax.npz" --out="$OUT/latency_torch.json" > "$OUT/latency_torch.log" 2>&1
echo "torch rc=$?"; grep -Ev "$FILTER" "$OUT/latency_torch.log" | tail -12

for V in fused int8; do
  stamp "3. $V drawn directly under a $CAP_GIB GiB cap"
  env ${FRACTION:+XLA_PYTHON_CLIENT_MEM_FRACTION=$FRACTION} XLA_PYTHON_CLIENT_PREALLOCATE=true \
    timeout -k 5 "$T_DIRECT" python $L --size="$SIZE" --direct --variants=$V --batches=1 --iters=$ITERS \
    --out="$OUT/direct_$V.json" > "$OUT/direct_$V.log" 2>&1; echo "direct $V rc=$?"
  grep -Ev "$FILTER" "$OUT/direct_$V.log" | tail -3
done

stamp "4. the serving table"
timeout -k 5 30 python benchmarks/serving_table.py --latency="$OUT/latency_jax.json" \
  --parity="$OUT/latency_torch.json" --direct="$OUT/direct_fused.json,$OUT/direct_int8.json" \
  --against=$AGAINST --out="$OUT/serving_layouts.json"; echo "table rc=$?"
python - "$OUT/latency_jax.json" <<'PY'
import json, sys
for r in json.load(open(sys.argv[1]))["rows"]:
    print(r.get("variant"), "dispatch_ms", r.get("dispatch_ms"), "hlo", r.get("hlo"), "delta GiB",
          r.get("device_delta_gib"), r.get("error", ""))
PY
rm -rf "$D/hf_$SIZE"
stamp "done"
