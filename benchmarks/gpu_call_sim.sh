# Device call (issue 8), one H100, about 550 s: the real sweep. Collect the in-distribution suite
# with the scripted expert into memory, train the `small` model (configs/sim.py:gpu, data.source
# memory, from scratch), sweep the six ensemblers (95% Wilson intervals), then time
# benchmarks/eval.py and benchmarks/sim.py on the GPU. Every stage has its own budget (see
# benchmarks/gpu_sim_pipeline.py); results go to $OUT (<= 8 files); the last lines are the table.
source benchmarks/gpu_setup.sh
python benchmarks/gpu_sim_pipeline.py --platform gpu --out "$OUT" --total_s 525
