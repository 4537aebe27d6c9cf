"""The auxiliary object-position loss's one switch (issue 39): `config.train.aux_object_weight`.

  python train.py --config=configs/sim.py --config.train.aux_object_weight=0.5 \
      --config.data.datasets="(('evla_sim_real6_56px_obj', 1.0),)"

`resolve(config)` turns the weight into what the parts need, in place, before anything is built:
  - model.overrides.object_head = train.aux_object_dims (3: the object's position; 6: + its target)
    (models/heads.ObjectPositionHead, reading the projector's image tokens);
  - loss.object_weight = the weight (training/loss.py, mean L1 on dataset-normalized positions);
  - collect.record_object = True (sim/collect.py records object_pos with every frame; the episodes
    themselves are the same as without it: it draws no random numbers).
The resolved config is the one saved beside the weights, so a restore rebuilds the head (which no
policy output reads; a checkpoint without it restores as before). Weight 0 (the default) changes
nothing: no head, no term, the same loss and gradients bit for bit (tests/training/test_aux_object.py).
It only edits a config; it builds nothing and reads no data.
"""

from __future__ import annotations


def weight(config) -> float:
    """train.aux_object_weight (0 when absent: configs from before the option)."""
    w = float((config.get("train") or {}).get("aux_object_weight", 0.0) or 0.0)
    if w < 0:
        raise ValueError(f"train.aux_object_weight={w}: use 0 (off) or a positive weight, e.g. 0.5")
    return w


def resolve(config):
    """Apply train.aux_object_weight to the model, loss and collection sections (in place; see the
    module docstring); returns the config. Idempotent; a no-op at weight 0."""
    w = weight(config)
    if w == 0:
        return config
    dims = int(config.train.get("aux_object_dims", 3))
    if dims not in (3, 6):
        raise ValueError(f"train.aux_object_dims={dims}: use 3 (the object's position) or 6 (+ its target)")
    have = int((config.model.get("overrides") or {}).get("object_head", 0) or 0)
    if have not in (0, dims):
        raise ValueError(f"model.overrides.object_head={have} but train.aux_object_dims={dims}: set one of them")
    with config.unlocked():
        config.model.overrides.object_head = dims
        config.loss.object_weight = w
        if config.get("collect") is not None:
            config.collect.record_object = True
    return config
