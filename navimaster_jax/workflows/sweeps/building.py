"""What a sweep run is: its config (base + --set + the variant's overrides + the seed), its evaluator's
config, and the fingerprints that key its shared preparation and its results (twins).

The sweep runner (sweeps/runner.py) re-exports these names.
"""

from __future__ import annotations

import hashlib
import json

import ml_collections

from navimaster_jax.workflows.kinds import workflow_for
from navimaster_jax.workflows.sweeps import spec as spec_mod
from navimaster_jax.workflows.sweeps.runs import RunSpec
from navimaster_jax.workflows.sweeps.spec import SweepError

__all__ = [
    "SWITCHED_OFF_BLOCKS",
    "base_config",
    "build_config",
    "build_eval_config",
    "prep_fingerprint",
    "run_fingerprint",
]


def build_config(run: RunSpec) -> ml_collections.ConfigDict:
    """The run's config: base get_config(arg), --set, the variant's overrides, the seed; validated.

    Raises:
      SweepError: unknown field or invalid value (naming the sweep, variant and field).
    """
    config = base_config(run)
    config = spec_mod.apply_overrides(config, run.overrides, where=run.where)
    if "seed" not in config:
        raise SweepError(f"{run.config}: the config has no 'seed' field")
    config.seed = int(config.seed) + int(run.seed)
    try:
        workflow_for(config).validate(config)
    except ValueError as e:
        raise SweepError(f"{run.where}: {e}") from None
    return config


def build_eval_config(run: RunSpec) -> ml_collections.ConfigDict | None:
    """The evaluator's config for a run (None = evaluation off): --eval_config's file, else the sweep config
    file's `eval_<sweep>(arg)` (a family's own evaluator) if it has one, else its `get_eval_config(arg)`."""
    if run.eval_config == "none":
        return None
    if run.eval_config:
        path, arg = spec_mod.split_config_arg(run.eval_config)
        config = spec_mod.load_module(path).get_config(arg)
    else:
        path, arg = spec_mod.split_config_arg(run.config)
        module = spec_mod.load_module(path)
        fn = getattr(module, f"eval_{run.sweep}", None) or getattr(module, "get_eval_config", None)
        if fn is None:
            return None
        config = fn(arg)
        if config is None:  # the config file's choice: no evaluator (the stand-in held-out eval still runs)
            return None
    config = spec_mod.apply_overrides(config, run.eval_set, where="--eval_set")
    from navimaster_jax.eval.config import validate as validate_eval

    try:
        validate_eval(config)
    except ValueError as e:
        raise SweepError(f"{run.where}: the evaluation config: {e}") from None
    return config


def prep_fingerprint(config: ml_collections.ConfigDict) -> str | None:
    """A short hash of what the workflow's shared preparation depends on (None: nothing to prepare)."""
    wf = workflow_for(config)
    key = wf.prep_key(wf.validate(config))
    if key is None:
        return None
    blob = json.dumps(spec_mod.jsonable(key), sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


# Config blocks with an `enabled` switch that were added after runs had finished: left out of the fingerprint
# while switched off, so those runs are still found as twins.
SWITCHED_OFF_BLOCKS = (("rollout", "dynamic_sampling"), ("online",))
# Blocks that only a sibling field's value uses (path, field, value), likewise left out while unused:
# optim.lora (issue #15) applies only with optim.trainable = "lora".
UNUSED_UNLESS = ((("optim", "lora"), "trainable", "lora"),)


def run_fingerprint(run: RunSpec, config: ml_collections.ConfigDict) -> str:
    """A hash of everything that decides a run's outcome: its full config (seed included) and eval config."""
    ev = build_eval_config(run)
    flat = config.to_dict()
    for path in SWITCHED_OFF_BLOCKS:  # added later and off: runs finished before them keep their fingerprint
        parent = flat
        for part in path[:-1]:
            parent = parent.get(part) if isinstance(parent, dict) else None
        block = parent.get(path[-1]) if isinstance(parent, dict) else None
        if isinstance(block, dict) and not block.get("enabled", False):
            del parent[path[-1]]
    for path, field, value in UNUSED_UNLESS:
        parent = flat
        for part in path[:-1]:
            parent = parent.get(part) if isinstance(parent, dict) else None
        if isinstance(parent, dict) and parent.get(field) != value:
            parent.pop(path[-1], None)
    blob = json.dumps(
        spec_mod.jsonable({"config": flat, "eval": None if ev is None else ev.to_dict()}),
        sort_keys=True,
        default=str,
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def base_config(run: RunSpec) -> ml_collections.ConfigDict:
    """The sweep's starting point: get_config(arg) with --set, without the variant's overrides."""
    path, arg = spec_mod.split_config_arg(run.config)
    config = spec_mod.load_module(path).get_config(arg)
    return spec_mod.apply_overrides(config, run.set_overrides, where="--set")
