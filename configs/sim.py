"""The embedded default: a model trained from scratch on our simulator's dataset of the $300 arm
(collected by the scripted expert on first use), then evaluated in the simulator.

  python train.py --config=configs/sim.py            # CPU-sized model (:cpu); resumes if interrupted
  python train.py --config=configs/sim.py:gpu        # the `small` model, longer schedule, for a GPU
  python train.py --config=configs/sim.py:cpu_looks  # the CPU default + randomized looks, augmentation, 12 tasks
  python train.py --config=configs/sim.py:debug      # the tiny model, a few steps (tests)
  python train.py --config=configs/sim.py:gpu --config.data.source=memory   # collect into RAM, no TF
"""

from configs.common import base_config, cpu_sized_model

# The CPU default's share of the in-distribution suite: every object, every direction, stacking
# and both drawer tasks (sim/tasks.py names).
CPU_TASKS = "pick_block_away,pick_ball_left,pick_rock_right,stack_block_on_block2,open_drawer,close_drawer"


def get_config(variant: str = "cpu"):
    c = base_config()
    c.name = f"sim_{variant}"
    c.workdir = f"runs/sim_{variant}"
    c.model.size = "small"
    c.model.overrides.lora_rank = 0  # from scratch: every parameter trains
    c.data.data_dir = "data/sim"
    c.data.datasets = [("evla_sim_real", 1.0)]
    c.data.shuffle_buffer = 2000
    c.data.augment = True

    # tasks: "" = the whole suite, else comma-separated names; num_envs: expert episodes per batch
    # val_episodes: more expert episodes per task, collected in the same pass and held out (never
    # trained on) for the open-loop validation while training (data_dir/<name>_val)
    # start_jitter: the arm's start pose randomized (sim/cpu_env.py); exec_noise: the std (m) of the
    # perturbation of the executed x/y moves, the expert's corrections recorded (sim/collect.py);
    # record_object: each frame's object_pos (the simulator's object, training only: the target of
    # train.aux_object_weight, which turns it on)
    c.collect = dict(enabled=True, suite="real", episodes=20, val_episodes=2, image_size=112, tasks="",
                     num_envs=16, start_jitter=0.0, exec_noise=0.0, record_object=False)

    c.optim.lr = 3e-4
    c.optim.schedule = "cosine"
    c.optim.warmup_steps = 50
    c.optim.total_steps = 1500
    c.optim.weight_decay = 0.01
    c.train.steps = 1500
    c.train.batch_size = 16
    c.train.save_every = 500
    c.train.log_every = 10

    c.eval.enabled = True
    c.eval.suite = "real"
    c.eval.episodes_per_task = 4
    c.eval.num_envs = 16
    c.eval.ensembler = "adahorizon"

    c.model.overrides.use_proprio = True  # the arm's pose and fingers as one more token (issue 16)
    c.train.eval_every = 0  # closed-loop checks on validation seeds while training (set per variant)
    c.train.eval_episodes = 2

    if variant == "cpu":
        # Sized for 2 CPU cores and about 30 minutes, everything included (README): the debug towers
        # with a wider 4-layer decoder (~1M parameters) at 56 px, on SIX of the twelve tasks of the
        # in-distribution suite (one per object and direction, stacking and both drawer tasks);
        # :gpu trains the whole suite. Augmentation is off: the in-distribution scenes never change
        # their look, and it did not speed learning here (docs/learning.md).
        cpu_sized_model(c)  # the debug towers, a 4-layer decoder of width 128, matmul attention, 2 devices
        # the decoder's sequence is most of a CPU step's time: the bare prompt (the instruction
        # alone) in the built-in word tokenizer (one id a word of the twin's instructions, bytes for
        # anything else: 13 tokens for the longest instruction where bytes need 57), so 76 text
        # positions hold it with the 56 action slots, and a step is 1.4x faster than with bytes
        # (benchmarks/cpu_step.py; docs/learning.md 2.8); its 316 ids + 256 bins make 572
        # (--config.model.tokenizer=builtin:bytes --config.model.overrides.vocab_size=515
        # --config.model.overrides.max_tokens=116 trains on bytes, as until 2026-12-18); the
        # attention as explicit matmuls (layers.attention "matmul"), twice as fast on a CPU as the
        # XLA path
        c.model.overrides.prompt = "bare"
        c.model.tokenizer = "builtin:words"
        c.model.overrides.max_tokens = 76
        c.model.overrides.vocab_size = 572
        # (cpu_sized_model: XLA:CPU runs this model's ops on one thread, so two CPU devices with half
        # the batch each keep both cores busy, about 1.3x the steps per second here)
        c.collect.tasks = CPU_TASKS
        c.collect.episodes = 46
        c.collect.val_episodes = 2  # 46 + 2 = 3 batches of 16
        c.collect.image_size = 56
        c.data.datasets = [("evla_sim_real6_56px", 1.0)]
        c.data.augment = False
        # what makes this policy read the image (docs/learning.md 2.7-2.9): noise on the arm's x and
        # y in the proprio token (about 1 cm and 2 cm: the last centimetres of an approach and a
        # carry must come from the image; the height and the fingers stay exact, the lift needs
        # them), each episode's first 8 frames shown 3 times (about half of each batch: the
        # approach, where only the image tells the layouts apart), a low lr over 4,400 steps.
        # Chosen on held-out episodes and validation seeds only: 98 of 144 validation episodes
        # with ACT, stacking 16 of 24 (0 in every earlier recipe), docs/learning.md 2.9
        c.data.proprio_noise = 0.15
        c.data.proprio_noise_dims = "x,y"
        c.data.head_frames = 8
        c.data.head_repeat = 3
        c.optim.lr = 5e-4
        c.optim.warmup_steps = 100
        c.optim.total_steps = 4400
        c.train.steps = 4400
        c.train.save_every = 1000
        c.train.eval_every = 1000
        c.eval.episodes_per_task = 8
        # ACT's temporal ensembling (a policy call every step, the overlapping chunks' continuous
        # actions averaged, weights exp(-0.01 i), i = 0 the oldest): on the validation seeds 80 of 144 episodes
        # against 74 for the continuous chunk executed whole and 79 for CogACT (docs/learning.md
        # 2.3). AdaHorizon with the paper's thresholds (0.03 / 0.06, about 5x this arm's mean action
        # of ~0.005 per step) executes the weaker discrete chunk almost whole (docs/evidence.md)
        c.eval.ensembler = "act_temporal"
    elif variant == "gpu":
        # the `small` model (42M) at 112 px on the whole in-distribution suite, with augmentation;
        # the bare prompt in the word tokenizer as on the CPU (76 text positions: the instruction
        # and the 56 action slots; + 64 patches + proprio)
        c.model.overrides.prompt = "bare"
        c.model.tokenizer = "builtin:words"
        c.model.overrides.max_tokens = 76
        c.model.overrides.vocab_size = 572
        # what made the CPU default read its image (docs/learning.md 2.7-2.9), carried over as is:
        # x/y noise in the proprio token, each episode's first 8 frames shown 3 times, and ACT's
        # temporal ensembling at evaluation. Chosen on the CPU model; unmeasured on this one (no
        # GPU has come since 2026-12-17)
        c.data.proprio_noise = 0.15
        c.data.proprio_noise_dims = "x,y"
        c.data.head_frames = 8
        c.data.head_repeat = 3
        c.eval.ensembler = "act_temporal"
        # half of the training episodes under the training randomization of the scene's look
        # (colours, light, texture, camera pose over ranges disjoint from ood_env's, sim/layout.py):
        # on the CPU model it raised new-environment success from 19% to 40-46% of 72 validation
        # episodes (docs/learning.md 2.11), at an in-distribution cost that the CPU budget's steps
        # do not pay back; this recipe has the steps and the model. Unmeasured on this model
        c.collect.appearance = "train_half"
        c.collect.episodes = 150
        c.collect.val_episodes = 3
        c.collect.num_envs = 51  # 150 + 3 = 3 batches of 51
        c.optim.total_steps = 6000
        c.train.steps = 6000
        c.train.batch_size = 64
        c.train.save_every = 1000
        c.train.eval_every = 1500
        c.eval.episodes_per_task = 50
        c.eval.num_envs = 50
    elif variant == "cpu_looks":
        # the CPU default plus what raised new-environment success most in the ablation of
        # docs/learning.md 2.11 (validation seeds, 72 episodes a suite): half of the episodes under the
        # training randomization of the look (disjoint from ood_env's ranges), image augmentation,
        # all twelve tasks (46 episodes each). On the default's six tasks: 45.8% on ood_env where the
        # default has 19.4%, but 50.0% in distribution (default 63.9%) and 14.6% on unseen tasks
        # (25.0%): not the default. Its own evaluation runs all twelve tasks it trains on
        c = get_config("cpu")
        c.name, c.workdir = "sim_cpu_looks", "runs/sim_cpu_looks"
        c.collect.appearance = "train_half"
        c.collect.tasks = ""
        c.data.augment = True
        c.data.datasets = [("evla_sim_real12_56px_looks", 1.0)]
    elif variant == "debug":
        c.model.size = "debug"
        c.model.overrides.use_proprio = False
        c.collect.episodes = 2
        c.collect.val_episodes = 1
        c.collect.num_envs = 3
        c.collect.image_size = 56
        c.data.datasets = [("evla_sim_real_debug", 1.0)]
        c.data.shuffle_buffer = 50
        c.optim.warmup_steps = 0
        c.optim.total_steps = 5
        c.train.steps = 5
        c.train.batch_size = 4
        c.train.save_every = 5
        c.eval.episodes_per_task = 1
        c.eval.num_envs = 2
    else:
        raise ValueError(f"unknown variant {variant!r}: use cpu, cpu_looks, gpu or debug")
    return c
