# One device call (one H100, <= 600 s): issue 10's latency figures and issue 9's 7B parity.
#   1. JAX (own process): random 7B weights of sane scale, exported once in the HF layout; serving
#      variants at batch 1 (the first also at 4/16/64, and profiled); outputs saved for parity.
#   2. PyTorch reference (own process, the same exported weights): batch 1/4/16/64, then the
#      parity of every JAX variant against torch bf16 and torch float32.
#   3. AdaHorizon alone on the GPU.
# Full logs and JSON go to $OUT; the tail shows the tables.
source benchmarks/gpu_setup.sh
D=/dev/shm; [ "$(df --output=avail -k /dev/shm | tail -1)" -gt 20000000 ] || D=/tmp
echo "weights folder: $D"; export XLA_PYTHON_CLIENT_MEM_FRACTION=0.9
L=benchmarks/policy_latency.py
timeout 345 python $L --size=7b --variants=fused,scan,fp8,fused-cudnn,int8 --batches=1 --more-batches=4,16,64 --more-after=3 \
  --more-variants=1 --iters=50 --time-budget=290 --export-hf=$D/hf7b --parity-out=$D/p.npz --profile=$OUT \
  --out=$OUT/latency_jax.json > $OUT/latency_jax.log 2>&1; echo "jax rc=$?"
grep -v -i "warn" $OUT/latency_jax.log | grep -v "^{" | tail -45
timeout 170 python $L --size=7b --torch-from=$D/hf7b --batches=1,4,16,64 --parity-in=$D/p.npz --iters=50 \
  --out=$OUT/latency_torch.json > $OUT/latency_torch.log 2>&1; echo "torch rc=$?"
grep -v -i "warn" $OUT/latency_torch.log | grep -v "^{" | tail -20
timeout 45 python benchmarks/adahorizon.py --platform gpu --batch 1 1024 8192 --iters 200 \
  --out $OUT/adahorizon_gpu.json 2>&1 | tail -8
