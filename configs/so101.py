"""An SO-101-style arm (6 joints + gripper) fine-tuned on a LeRobotDataset recorded with LeRobot:
joint-space absolute actions (the next joint positions), a front camera and a wrist camera.

  python train.py --config=configs/so101.py --config.data.datasets="[('lerobot:/data/so101_pick', 1.0)]"
  python train.py --config=configs/so101.py:debug     # the tiny model on the committed fixture (tests)
Mix it with RLDS data by listing both: [("lerobot:/data/so101_pick", 1.0), ("evla_arm_pick", 0.5)]
(with --config.data.data_dir for the RLDS ones). config.data.lerobot maps LeRobot's columns to
ours (evla_jax/data/lerobot.py, `lerobot_spec`); change it to the camera names of your recording
(`meta/info.json`, features of dtype "video"). A real SO-101 has 5 joints + gripper: its 6-dim
actions need action_dim 6 in the model (model.overrides.action_dim=6) and a 6-entry norm mask.
"""

from configs.common import base_config


def get_config(variant: str = "gpu"):
    c = base_config()
    c.name = f"so101_{variant}"
    c.workdir = f"runs/so101_{variant}"
    c.data.datasets = [("lerobot:data/so101_pick", 1.0)]
    c.data.lerobot = dict(
        image="observation.images.front",  # third-person camera
        wrist="observation.images.wrist",
        state="observation.state",  # 6 joint positions + gripper, as the arm reports them
        action="action",  # 6 target joint positions + gripper target: absolute, joint space
        action_mode="absolute",
        gripper_transform="none",  # LeRobot grippers are positions (0..100), not LIBERO's -1/+1
        proprio_slices=((0, 7),),
        action_norm_mask=(True,) * 7,  # joint angles and the gripper position all get BOUNDS_Q99
    )
    c.data.shuffle_buffer = 5000
    c.model.size = "7b"
    c.model.overrides.lora_rank = 32
    c.model.overrides.lora_alpha = 16.0
    c.model.overrides.use_wrist = True
    c.optim.lr = 5e-4
    c.optim.schedule = "cosine"
    c.optim.warmup_steps = 200
    c.optim.total_steps = 20_000
    c.train.steps = 20_000
    c.train.batch_size = 8
    c.train.save_every = 2000
    if variant == "debug":
        c.data.datasets = [("lerobot:tests/data/fixtures/lerobot/v30", 1.0)]
        c.data.shuffle_buffer = 20
        c.model.size = "debug"
        c.model.overrides.lora_rank = 0
        c.optim.warmup_steps = 0
        c.optim.total_steps = c.train.steps = 2
        c.train.batch_size = 4
        c.train.save_every = 2
        c.train.log_every = 1
    elif variant != "gpu":
        raise ValueError(f"unknown variant {variant!r}: use gpu or debug")
    return c
