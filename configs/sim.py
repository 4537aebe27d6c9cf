"""The embedded default: a model trained from scratch on our simulator's dataset of the $300 arm
(collected by the scripted expert on first use), then evaluated in the simulator.

  python train.py --config=configs/sim.py            # CPU-sized model (:cpu); resumes if interrupted
  python train.py --config=configs/sim.py:gpu        # the `small` model, longer schedule, for a GPU
  python train.py --config=configs/sim.py:debug      # the tiny model, a few steps (tests)
  python train.py --config=configs/sim.py:gpu --config.data.source=memory   # collect into RAM, no TF
"""

from configs.common import base_config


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
    c.collect = dict(enabled=True, suite="real", episodes=20, val_episodes=2, image_size=112, tasks="",
                     num_envs=16)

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

    if variant == "cpu":
        # The `small` model needs ~1 s a forward on 2 CPU cores; on the CPU the default trains the
        # debug towers with a wider 4-layer decoder instead (~1M parameters) at 56 px.
        c.model.size = "debug"
        c.model.overrides.llm_width = 128
        c.model.overrides.llm_depth = 4
        c.model.overrides.llm_heads = 4
        c.model.overrides.llm_kv_heads = 4
        c.model.overrides.llm_mlp_dim = 344
        c.collect.episodes = 10
        c.collect.image_size = 56
        c.data.datasets = [("evla_sim_real_56px", 1.0)]
        c.optim.total_steps = 1000
        c.train.steps = 1000
        c.train.save_every = 250
    elif variant == "gpu":
        c.collect.episodes = 200
        c.optim.total_steps = 20_000
        c.train.steps = 20_000
        c.train.batch_size = 64
        c.train.save_every = 2000
        c.eval.episodes_per_task = 20
        c.eval.num_envs = 64
    elif variant == "debug":
        c.model.size = "debug"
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
        raise ValueError(f"unknown variant {variant!r}: use cpu, gpu or debug")
    return c
