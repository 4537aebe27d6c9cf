"""LIBERO training configs.

The paper's LIBERO fine-tuning (variants spatial | object | goal | 10): OpenVLA-7B + LoRA r=32
(alpha 16), joint CE + L1 (lambda 1), batch 8 x accumulation 4, AdamW 5e-4 (x0.1 at 100k steps),
100k+ steps, on OpenVLA-OFT's modified_libero_rlds:

  python train.py --config=configs/libero.py:spatial --config.data.data_dir=DATA \\
      --config.init_from=CKPT_FROM_evla_jax.weights.import_openvla

A small model trained from scratch on the scripted expert's LIBERO-Spatial demonstrations, written
in the same layout by `python -m evla_jax.recipes.libero_demos --out=data/libero` (docs/libero.md):

  python train.py --config=configs/libero.py:scripted       # one GPU, about 9 minutes
  python train.py --config=configs/libero.py:scripted_cpu   # 2 CPU cores, about 60 minutes

:debug is the tiny model on a generated LIBERO-layout dataset (tests).
"""

from configs.common import base_config, cpu_sized_model

SUITES = {"spatial": "libero_spatial_no_noops", "object": "libero_object_no_noops",
          "goal": "libero_goal_no_noops", "10": "libero_10_no_noops"}
SCRATCH = ("scripted", "scripted_cpu")


def _scratch(c, variant: str):
    """From scratch (every parameter trains) with both cameras and the proprio token, as OFT's
    LIBERO policy sees them; the instruction alone as the prompt in the built-in word tokenizer
    (LIBERO-Spatial's longest instruction is 31 ids, + the 56 action slots: 96 positions)."""
    c.model.overrides.lora_rank = 0
    c.model.overrides.use_wrist = True
    c.model.overrides.use_proprio = True
    c.model.overrides.prompt = "bare"
    c.model.tokenizer = "builtin:words"
    c.model.overrides.max_tokens = 96
    c.model.overrides.vocab_size = 572
    c.data.data_dir = "data/libero"  # where the README's libero_demos command writes
    c.data.datasets = [(SUITES["spatial"], 1.0)]
    c.optim.schedule = "cosine"
    c.optim.weight_decay = 0.01
    c.optim.grad_accum = 1
    c.eval.enabled = False  # LIBERO is evaluated by eval.py --benchmark=libero (OFT's protocol)
    if variant == "scripted":
        # the `small` model (42M) at 112 px; ~14 ms a step at batch 8 on an H200
        # (benchmarks/results/train_step_gpu.json); the time budget stops it inside a 9-minute run
        # (compile ~1.5 min + statistics + 7 minutes of steps)
        c.model.size = "small"
        c.data.shuffle_buffer = 20_000
        c.data.augment = True  # OFT's crop / colour jitter; evaluation then takes the centre crop
        c.optim.lr = 3e-4
        c.optim.warmup_steps = 200
        c.optim.total_steps = 6000
        c.train.steps = 6000
        c.train.batch_size = 64
        c.train.time_budget_s = 420.0
        c.train.save_every = 1000
        c.train.log_every = 50
    else:
        # sim.py:cpu's recipe for 2 CPU cores: the debug towers with a 4-layer 128-wide decoder
        # (~1M parameters) at 56 px, two CPU devices of one core each, matmul attention
        cpu_sized_model(c)
        c.data.shuffle_buffer = 5000
        c.data.augment = False
        # sim.py:cpu's ingredients that made its policy read the image (docs/learning.md 2.7-2.9),
        # carried over unmeasured on LIBERO: noise on the eef's x and y in the proprio token (the
        # last centimetres of the reach must come from the image) and each episode's first 8
        # frames shown 3 times (the approach, where the layout decides the motion)
        c.data.proprio_noise = 0.15
        c.data.proprio_noise_dims = "x,y"
        c.data.head_frames = 8
        c.data.head_repeat = 3
        c.optim.lr = 5e-4
        c.optim.warmup_steps = 100
        c.optim.total_steps = 8000
        c.train.steps = 8000
        c.train.batch_size = 16
        c.train.time_budget_s = 3000.0  # 50 minutes of steps; statistics and start-up make the hour
        c.train.save_every = 1000
        c.train.log_every = 20


def get_config(variant: str = "spatial"):
    c = base_config()
    c.name = f"libero_{variant}"
    c.workdir = f"runs/libero_{variant}"
    c.model.size = "7b"
    c.model.overrides.lora_rank = 32
    c.model.overrides.lora_alpha = 16.0
    c.optim.lr = 5e-4
    c.optim.schedule = "step"
    c.optim.decay_steps = 100_000
    c.optim.grad_accum = 4
    c.train.batch_size = 8
    c.train.steps = 150_000
    c.train.save_every = 10_000
    c.train.log_every = 10
    if variant == "debug":
        c.model.size = "debug"
        c.model.overrides.lora_rank = 4
        c.model.overrides.lora_alpha = 8.0
        c.optim.grad_accum = 1
        c.train.steps = 20
        c.train.save_every = 10
        c.data.datasets = [("libero_spatial_no_noops", 1.0)]
        c.data.shuffle_buffer = 100
    elif variant in SUITES:
        c.data.datasets = [(SUITES[variant], 1.0)]
    elif variant in SCRATCH:
        _scratch(c, variant)
    else:
        raise ValueError(f"unknown variant {variant!r}: use one of {sorted(SUITES) + ['debug', *SCRATCH]}")
    return c
