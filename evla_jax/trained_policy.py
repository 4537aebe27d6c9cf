"""The one constructor of a trained policy (openpi's create_trained_policy): a train.py checkpoint
-> its model, weights, run config, the dataset statistics it unnormalizes with, the prompt
tokenizer, the inference transform that training used (transforms.PolicyTransform, built the way
recipes/pipeline.py builds it), and an ensembler factory bound to the model's chunk length,
action dimension and statistics.

    tp = create_trained_policy("runs/sim_cpu")      # latest step; weights only (no optimizer)
    tp.transform.eval_crop_scale                     # 0.9 when training cropped (data.augment), else 1.0
    ens, cfg = tp.make_ensembler("act_temporal")     # sized for this model (any chunk length)
    mcfg, graphdef, params, layout, why = tp.serving("auto")   # the layout export and eval serve

Every consumer starts here: evaluation (policy.load_policy, so sweep / libero / evidence), the
portable export (export.py, which deploy/ runs), the Hugging Face export (weights/export_hf.py).
The rules they used to write each their own way live here once:
  dataset   `dataset` if given (it must have statistics); else the run's first training dataset;
            else the only one; else an error naming them (choose_dataset)
  crop      the run config's data.augment (configs/common.py's default, True, where a config lacks
            it): training's random 0.9-area crop -> the 0.9 centre crop at inference, else none
  action    the dataset's registered DatasetSpec; an unknown dataset is an error naming the fix
  mode      (pass action_mode=), never a silent "delta"

This file sits between evla_jax.checkpoints (below) and its consumers (above); it imports no
training, evaluation, export or weights code.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Mapping
from typing import Any


def choose_dataset(table: Mapping, dataset: str | None = None, config: Mapping | None = None) -> str:
    """The dataset whose statistics a policy unnormalizes with (the rule in the module docstring).
    `table`: {name: statistics} (OpenVLA's dataset_statistics layout); `config`: the run's."""
    if not table:
        raise ValueError("the dataset statistics are empty: the checkpoint must hold the statistics its "
                         "actions were normalized with (dataset_statistics.json; train.py saves them)")
    if dataset is not None:
        if dataset not in table:
            raise KeyError(f"no statistics for dataset {dataset!r}; the checkpoint's statistics hold "
                           f"{sorted(table)}: pass --dataset=one of those")
        return dataset
    first = [d[0] for d in ((config or {}).get("data") or {}).get("datasets", []) if d]
    if first and first[0] in table:
        return first[0]
    if len(table) == 1:
        return next(iter(table))
    raise ValueError(f"the statistics hold datasets {sorted(table)} and the run's config names none of them "
                     f"first: pass --dataset=NAME (OpenVLA's unnorm_key) to choose the one to unnormalize with")


def select_statistics(statistics: Mapping, dataset: str | None = None,
                      config: Mapping | None = None) -> tuple[str, dict]:
    """(name, entry) of one dataset in OpenVLA's dataset_statistics layout {name: {"action": ...}},
    chosen by choose_dataset (given; else the run config's first; else the only one); a bare
    entry (one dataset's statistics) is taken as it is."""
    if not isinstance(statistics, Mapping) or not statistics:
        raise ValueError("dataset statistics are empty: the checkpoint must hold the statistics its "
                         "actions were normalized with (dataset_statistics.json)")
    if "action" in statistics:  # a bare entry
        return dataset or "dataset", dict(statistics)
    dataset = choose_dataset(statistics, dataset, config)
    entry = statistics[dataset]
    if "action" not in entry or not {"q01", "q99"} <= set(entry["action"]):
        raise KeyError(f"statistics of {dataset!r} lack action q01/q99 (OpenVLA's BOUNDS_Q99 layout)")
    return dataset, dict(entry)


def action_mode_of(dataset: str, action_mode: str | None = None) -> str:
    """`action_mode` if given, else the registered DatasetSpec's ("delta" | "absolute")."""
    if action_mode is None:
        from evla_jax.data.datasets import get_spec

        try:
            action_mode = get_spec(dataset).action_mode
        except KeyError:
            raise ValueError(f"dataset {dataset!r} has no registered DatasetSpec, so its action mode is "
                             f"unknown: pass action_mode='delta' or 'absolute' (--action-mode)") from None
    if action_mode not in ("delta", "absolute"):
        raise ValueError(f"action_mode={action_mode!r}: use 'delta' or 'absolute'")
    return action_mode


def trained_with_crop(config: Mapping | None) -> bool:
    """Whether the run trained with the random crop (config.data.augment; configs/common.py: True)."""
    return bool(((config or {}).get("data") or {}).get("augment", True))


@dataclasses.dataclass(frozen=True, eq=False)
class TrainedPolicy:
    """A restored checkpoint with everything inference needs (create_trained_policy builds it)."""

    model_config: Any  # the training layout's ModelConfig
    graphdef: Any
    params: Any  # nnx.State of nnx.split(model): the weights, one device
    config: dict  # the run's config as train.py saved it
    statistics_table: dict  # {dataset: OpenVLA statistics entry}, every dataset the run saw
    directory: str = ""
    step: int | None = None
    dataset_given: str | None = None
    action_mode_given: str | None = None

    @functools.cached_property
    def dataset(self) -> str:
        """The dataset the actions are unnormalized with (choose_dataset)."""
        if not self.statistics_table:
            raise ValueError(f"checkpoint {self.directory} holds no dataset statistics: it cannot "
                             f"unnormalize actions; save with dataset_statistics= (train.py does)")
        return choose_dataset(self.statistics_table, self.dataset_given, self.config)

    @property
    def chunk_len(self) -> int:
        return int(self.model_config.chunk_len)

    @property
    def action_dim(self) -> int:
        return int(self.model_config.action_dim)

    @property
    def tokenizer_name(self) -> str | None:
        """The run's model.tokenizer (None: the byte tokenizer)."""
        return (self.config.get("model") or {}).get("tokenizer")

    @functools.cached_property
    def tokenizer(self):
        from evla_jax.actions.tokenizer import check_fits, get_tokenizer

        tok = get_tokenizer(self.tokenizer_name)
        check_fits(tok, self.model_config.first_bin_id, f"the checkpoint {self.directory}")
        return tok

    @functools.cached_property
    def statistics(self):
        """The chosen dataset's DatasetStatistics."""
        from evla_jax.data.statistics import load_statistics

        return load_statistics({self.dataset: self.statistics_table[self.dataset]})[self.dataset]

    @property
    def statistics_entry(self) -> dict:
        return dict(self.statistics_table[self.dataset])

    @functools.cached_property
    def action_mode(self) -> str:
        return action_mode_of(self.dataset, self.action_mode_given)

    @functools.cached_property
    def transform(self):
        """The PolicyTransform training built (recipes/pipeline.py), for the chosen dataset."""
        from evla_jax.transforms import PolicyTransform

        overrides = {} if trained_with_crop(self.config) else {"augment": None}
        return PolicyTransform.from_config(self.model_config, [self.statistics], self.tokenizer, **overrides)

    @property
    def crop_scale(self) -> float:
        """The eval centre crop: transform.eval_crop_scale, read from the config alone (no model needed)."""
        from evla_jax.data.augment import AugmentConfig

        return AugmentConfig().crop_scale if trained_with_crop(self.config) else 1.0

    @functools.cached_property
    def make_ensembler(self) -> Callable:
        """make(spec) -> (Ensembler, {"name", **options}): registry.factory at this model's sizes."""
        from evla_jax.actions import registry

        a = self.statistics.action
        return registry.factory(self.chunk_len, self.action_dim, a.q01, a.q99)

    def default_ensembler(self) -> str:
        """The ensembler the run was evaluated with (config.eval.ensembler), else adahorizon."""
        return (self.config.get("eval") or {}).get("ensembler") or "adahorizon"

    def serving(self, layout: str = "auto", table: str | None = None):
        """(model_config, graphdef, params, layout, why) of serving `layout` ("auto": serving.py's
        rule for this model size; "as_trained": the weights as restored)."""
        from evla_jax import serving

        serving.check_layout(layout)
        layout, why = serving.resolve(layout, self.model_config.name, table)
        if layout == "as_trained":
            return self.model_config, self.graphdef, self.params, layout, why
        from evla_jax.models.inference import to_serving_layout

        return (*to_serving_layout(self.model_config, self.params, layout), layout, why)

    @property
    def source(self) -> dict:
        return {"checkpoint": self.directory, "step": self.step}


def create_trained_policy(checkpoint_dir: str, step: int | None = None, *, dataset: str | None = None,
                          action_mode: str | None = None, sharding=None) -> TrainedPolicy:
    """The policy train.py saved in `checkpoint_dir` (a run's workdir or its checkpoints/ folder):
    checkpoints.restore_policy (weights only, one device unless `sharding`), then the rules of the
    module docstring. The dataset, tokenizer, transform and action mode are chosen and built
    when first used (the Hugging Face export needs none of them: it carries every dataset's
    statistics, or none)."""
    from evla_jax.checkpoints import restore_policy

    mcfg, graphdef, params, meta = restore_policy(checkpoint_dir, step, sharding=sharding)
    return TrainedPolicy(model_config=mcfg, graphdef=graphdef, params=params, config=meta["config"] or {},
                         statistics_table=dict(meta["dataset_statistics"] or {}), directory=meta["directory"],
                         step=meta["step"], dataset_given=dataset, action_mode_given=action_mode)
