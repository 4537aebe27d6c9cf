"""Fields shared by every training config (ml_collections). Override any on the command line:
python train.py --config=configs/sim.py --config.train.steps=100 --config.optim.lr=1e-4
"""

import ml_collections


def base_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.name = "run"
    c.workdir = "runs/run"  # checkpoints, TensorBoard events, eval reports
    c.seed = 7

    c.model = ml_collections.ConfigDict()
    c.model.size = "debug"  # debug | small | 7b
    c.model.overrides = ml_collections.ConfigDict()  # any ModelConfig field, e.g. lora_rank
    c.model.tokenizer = ml_collections.FieldReference(None, field_type=str)  # tokenizer.model path; None = byte tokenizer
    c.init_from = ml_collections.FieldReference(None, field_type=str)  # imported checkpoint (weights/)

    c.data = ml_collections.ConfigDict()
    c.data.data_dir = ml_collections.FieldReference(None, field_type=str)
    c.data.datasets = [("libero_spatial_no_noops", 1.0)]
    c.data.shuffle_buffer = 10_000
    c.data.augment = True
    # the first head_frames frames of every episode, emitted head_repeat times an epoch
    # (data/sampler.py); 1 = every frame once
    c.data.head_repeat = 1
    c.data.head_frames = 1
    # training only: std of Gaussian noise on the normalized proprio (transforms.PolicyTransform)
    c.data.proprio_noise = 0.0
    # the dims it is added to: "" every dim, else comma-separated names of transforms.PROPRIO_NAMES
    # (x, y, z, roll, pitch, yaw, finger_l, finger_r), e.g. "x,y": the height and fingers stay exact
    c.data.proprio_noise_dims = ""
    c.data.fake = False  # synthetic batches of the right shapes (throughput runs, no dataset needed)
    # "rlds": datasets under data_dir (TensorFlow reads them); "memory": the sim expert's episodes
    # collected in this process into RAM (config.collect; no TensorFlow, nothing written)
    c.data.source = "rlds"
    # source="memory" only: every frame placed on the accelerator once, each batch drawn and
    # transformed inside the jitted train step (data/device.py), within device_budget_gib
    c.data.device_resident = False
    c.data.device_budget_gib = 16.0

    c.loss = ml_collections.ConfigDict()
    c.loss.l1_weight = 1.0
    c.loss.ce_weight = 1.0
    c.loss.include_stop_token = True
    c.loss.mask_padded_actions = False
    c.loss.waypoint_weight = 0.0  # > 0 with model.overrides.waypoint_head=True: the auxiliary waypoint term

    c.optim = ml_collections.ConfigDict()
    c.optim.lr = 5e-4
    c.optim.schedule = "step"
    c.optim.warmup_steps = 0
    c.optim.decay_steps = 100_000
    c.optim.decay_factor = 0.1
    c.optim.total_steps = 150_000
    c.optim.weight_decay = 0.0
    c.optim.grad_clip = 1.0
    c.optim.grad_accum = 1

    c.train = ml_collections.ConfigDict()
    c.train.steps = 1000  # optimizer steps
    c.train.batch_size = 8  # global micro-batch
    c.train.log_every = 10
    c.train.save_every = 1000
    c.train.keep = 3
    c.train.async_save = True
    c.train.eval_every = 0  # optimizer steps between closed-loop checks on validation seeds (0: none)
    c.train.eval_episodes = 2  # episodes per task of each closed-loop check
    c.train.val_every = 0  # optimizer steps between held-out open-loop checks (0: steps // 10)
    c.train.mesh_data = -1
    c.train.mesh_fsdp = 1
    c.train.host_devices = 0  # > 1: split a CPU-only host into that many XLA devices (train.py)
    c.train.fsdp_min_size = 2**18  # parameters smaller than this stay replicated
    c.train.profile = False
    c.train.time_budget_s = 0.0  # > 0: save and stop after this many seconds of training
    # issue 39: > 0 adds weight * L1 of a training-only head predicting the manipulated object's position
    # (aux_object_dims 3; 6: + its target) from the image tokens, against the simulator's state recorded
    # by the collector (training/aux_object.py resolves it into model, loss and collect); 0: off, as before
    c.train.aux_object_weight = 0.0
    c.train.aux_object_dims = 3

    c.eval = ml_collections.ConfigDict()
    c.eval.enabled = False  # evaluate in the simulator at the end of training
    c.eval.suite = "in_distribution"
    c.eval.episodes_per_task = 10
    c.eval.num_envs = 32
    c.eval.ensembler = "adahorizon"
    # Rollout path of the closed-loop checks and the final evaluation: "cpu" = MuJoCo C envs on every
    # core with the policy (and the renderer) on the accelerator; "mjx" = one jitted scan on the GPU,
    # which compiles once per task (about 90 s each on an H200, so 12 tasks take ~18 min before the
    # first episode); "auto" = mjx on accelerators. The cpu path suits the few-episode checks.
    c.eval.backend = "cpu"
    # Final evaluation seed; None: config.seed + 200_000 (recipes.pipeline.eval_seed), a stream
    # disjoint from the training data (config.seed) and from validation (config.seed + 100_000).
    c.eval.seed = ml_collections.FieldReference(None, field_type=int)
    return c


def cpu_sized_model(c: ml_collections.ConfigDict) -> None:
    """The model sized for 2 CPU cores (configs/sim.py:cpu, configs/libero.py:scripted_cpu): the debug
    towers with a 4-layer decoder of width 128 (~1M parameters), the attention as explicit matmuls
    (twice as fast on a CPU as the XLA path), two XLA CPU devices of one core each."""
    c.model.size = "debug"
    c.model.overrides.llm_width = 128
    c.model.overrides.llm_depth = 4
    c.model.overrides.llm_heads = 4
    c.model.overrides.llm_kv_heads = 4
    c.model.overrides.llm_mlp_dim = 344
    c.model.overrides.attention_impl = "matmul"
    c.train.host_devices = 2
