"""The recipes layer: a config made into a run (collect -> statistics -> stream -> transform ->
train -> evaluate), above every stage it wires.

    evla_jax.recipes.pipeline    train_from_config (train.py's whole job), the training hooks
    evla_jax.recipes.collect     the simulator's dataset for a config (disk or memory), its record
    evla_jax.recipes.run_status  what a run folder says about itself, and the seed streams (no jax)

Arrows point one way (tests/test_import_graph.py): recipes imports training, evaluation, sim,
data, weights and the shared layers below them; none of those imports recipes. This file imports
nothing, so `recipes.run_status` stays cheap for train.py's first checks.
"""
