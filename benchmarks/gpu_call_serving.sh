# The serving questions of issue 43, one GPU process group per question, each under its own budget:
#   bash benchmarks/gpu_call_serving.sh ref a b      # one device call (<= ~8 min)
#   bash benchmarks/gpu_call_serving.sh c d          # a second call (<= ~6.5 min)
# (carry: .wheels, as every device call here; see benchmarks/gpu_setup.sh / fetch_wheels.sh)
#
#   ref  the same random 7B weights as every other question (benchmarks/common.random_state, seed 0),
#        exported once (HF layout) for PyTorch: the fused layout timed (the same-card baseline), torch
#        eager-sdpa bf16 timed, and torch's bf16 / fp32 outputs on the parity observation saved to
#        $OUT/torch_ref.npz with a fingerprint of the weights.  ~200 s (export ~115 s).  T_REF=290
#   a    int8g (group 128), int8 (per channel), int4 (group 128): speed + parity vs torch bf16
#        (benchmarks/quant_gpu_layouts.py; int8g and int4 profiled).  ~150 s.  T_A=240
#   b    fp8 (e4m3 weights, per-channel scales, per-token activation scales, fp8 GEMMs where XLA
#        rewrites them): speed + parity, and single decoder GEMMs of every layout at the 7B's shapes
#        (is the fp8 cuBLASLt GEMM picked, each GEMM against its weight-read floor).  ~90 s.  T_B=150
#   c    the direct-draw gap (benchmarks/quant_gpu_direct.py): three processes, fused layout:
#        drawn directly under the 20 GiB cap / drawn directly with room / converted with room, each
#        with its diagnostics (fixed vs rotated inputs, cProfile of the dispatch, output addresses,
#        leaves re-copied, no command buffers, the HLO's sha256).  ~80 s each.  T_C=290
#   d    the pad fusions: the fused layout's HLO pads listed, the vision MLP padded once at load
#        (evla_jax/models/serving_pad.py), both timed, the padded one's outputs vs the unpadded.
#        ~100 s.  T_D=180
# a and b need ref's torch_ref.npz from the same call (its file is checked against the weights they
# draw); without it they still time, with no parity. Everything is written to $OUT as it goes:
#   ref_jax.json/.log, ref_torch.json/.log, torch_ref.npz, a_layouts.json/.log, profile_int8g/,
#   profile_int4/, b_fp8.json/.log, c_direct_cap.json, c_direct_room.json, c_conv_room.json (+ .log,
#   .hlo.gz), d_pad.json/.log, serving_layouts.json (the join of ref + a + b; the packaged table
#   evla_jax/serving_layouts.json changes only when the lead runs serving_table.py --install).
#
# CPU rehearsal (what was run before handing it over; debug model):
#   REHEARSAL=1 SIZE=debug OUT=/tmp/serving_rehearsal nice -n 10 bash benchmarks/gpu_call_serving.sh ref a b c d
set -u
QUESTIONS=${*:-ref a b c d}
SIZE=${SIZE:-7b}; CAP_GIB=${CAP_GIB:-20}
T_REF=${T_REF:-290}; T_A=${T_A:-240}; T_B=${T_B:-150}; T_C=${T_C:-290}; T_D=${T_D:-180}
OUT=${OUT:-/tmp/serving_out}; mkdir -p "$OUT"
FILTER='FutureWarning|DeprecationWarning|UserWarning|warnings.warn|^\s*$|^\{'
T0=$(date +%s); stamp() { echo "--- $1 at +$(( $(date +%s) - T0 )) s"; }
if [ "${REHEARSAL:-0}" = 1 ]; then
  export PYTHONPATH=$PWD JAX_PLATFORMS=cpu; AGAINST=torch_fp32_cpu; ITERS=5; FRACTION=""; ROOM=""
else
  source benchmarks/gpu_setup.sh
  AGAINST=torch_bf16; ITERS=50; ROOM=0.9
  TOTAL_MIB=$(nvidia-smi --query-gpu=memory.total --format=csv,noheader,nounits | head -1)
  FRACTION=$(python -c "print(f'{min(0.95, $CAP_GIB * 1024 / $TOTAL_MIB):.4f}')")
fi
D=/dev/shm; [ "$(df --output=avail -k /dev/shm | tail -1)" -gt 20000000 ] || D=/tmp
echo "questions: $QUESTIONS; size $SIZE, cap $CAP_GIB GiB = fraction ${FRACTION:-none}, parity against $AGAINST"
room() { env ${ROOM:+XLA_PYTHON_CLIENT_MEM_FRACTION=$ROOM} "$@"; }
left() { echo $(( $1 - ($(date +%s) - $2) )); }  # left BUDGET START: seconds left of a question's budget
show() { grep -Ev "$FILTER" "$1" | tail -"${2:-12}"; }

for Q in $QUESTIONS; do
  S=$(date +%s)
  case $Q in
  ref)
    stamp "ref: jax fused + export (budget $T_REF s)"
    room timeout -k 5 $(( T_REF - 60 )) python benchmarks/policy_latency.py --size="$SIZE" --variants=fused \
      --batches=1 --iters=$ITERS --export-hf="$D/hf_$SIZE" --parity-out="$OUT/ref_parity_jax.npz" \
      --out="$OUT/ref_jax.json" > "$OUT/ref_jax.log" 2>&1; echo "ref jax rc=$?"; show "$OUT/ref_jax.log" 4
    stamp "ref: torch bf16 reference"
    timeout -k 5 "$(left $T_REF $S)" python benchmarks/policy_latency.py --size="$SIZE" --torch-from="$D/hf_$SIZE" \
      --batches=1 --iters=$ITERS --parity-in="$OUT/ref_parity_jax.npz" --ref-out="$OUT/torch_ref.npz" \
      --out="$OUT/ref_torch.json" > "$OUT/ref_torch.log" 2>&1; echo "ref torch rc=$?"; show "$OUT/ref_torch.log" 8
    rm -rf "$D/hf_$SIZE" ;;
  a)
    stamp "a: int8g, int8, int4 (budget $T_A s)"
    room timeout -k 5 "$T_A" python benchmarks/quant_gpu_layouts.py --size="$SIZE" --variants=int8g,int8,int4 \
      --iters=$ITERS --ref="$OUT/torch_ref.npz" --time-budget=$(( T_A - 45 )) --profile="$OUT" \
      --profile-variants=int8g,int4 --out="$OUT/a_layouts.json" > "$OUT/a_layouts.log" 2>&1
    echo "a rc=$?"; show "$OUT/a_layouts.log" 5 ;;
  b)
    stamp "b: fp8 + single GEMMs (budget $T_B s)"
    room timeout -k 5 "$T_B" python benchmarks/quant_gpu_layouts.py --size="$SIZE" --variants=fp8 --gemm \
      --iters=$ITERS --ref="$OUT/torch_ref.npz" --time-budget=$(( T_B - 45 )) \
      --out="$OUT/b_fp8.json" > "$OUT/b_fp8.log" 2>&1
    echo "b rc=$?"; show "$OUT/b_fp8.log" 18 ;;
  c)
    for CELL in direct_cap direct_room conv_room; do
      case $CELL in
        direct_cap) BUILD=direct; FR=$FRACTION ;; direct_room) BUILD=direct; FR=$ROOM ;; conv_room) BUILD=converted; FR=$ROOM ;;
      esac
      L=$(left $T_C $S); [ "$L" -gt 100 ] && L=100
      [ "$L" -gt 20 ] || { echo "c $CELL: skipped (budget spent)"; continue; }
      stamp "c: $CELL (fraction ${FR:-none}, $L s)"
      env ${FR:+XLA_PYTHON_CLIENT_MEM_FRACTION=$FR} XLA_PYTHON_CLIENT_PREALLOCATE=true timeout -k 5 "$L" \
        python benchmarks/quant_gpu_direct.py --size="$SIZE" --build=$BUILD --iters=$ITERS \
        --out="$OUT/c_$CELL.json" --hlo-out="$OUT/c_$CELL.hlo.gz" > "$OUT/c_$CELL.log" 2>&1
      echo "c $CELL rc=$?"; show "$OUT/c_$CELL.log" 7
    done ;;
  d)
    stamp "d: pad fusions (budget $T_D s)"
    room timeout -k 5 "$T_D" python benchmarks/quant_gpu_pad.py --size="$SIZE" --iters=$ITERS \
      --out="$OUT/d_pad.json" > "$OUT/d_pad.log" 2>&1; echo "d rc=$?"; show "$OUT/d_pad.log" 4 ;;
  *) echo "unknown question $Q (use ref a b c d)" ;;
  esac
done

if [ -f "$OUT/ref_jax.json" ] && { [ -f "$OUT/a_layouts.json" ] || [ -f "$OUT/b_fp8.json" ]; }; then
  stamp "the serving table (ref + a + b; not installed)"
  LAT=$(ls "$OUT"/ref_jax.json "$OUT"/a_layouts.json "$OUT"/b_fp8.json 2>/dev/null | paste -sd,)
  timeout -k 5 30 python benchmarks/serving_table.py --latency="$LAT" --parity="$OUT/ref_torch.json" \
    --against=$AGAINST --out="$OUT/serving_layouts.json"; echo "table rc=$?"
fi
stamp "done"
