"""Orbax checkpoints of a GRPO run: atomic, last K kept, resumed automatically from the workdir.

A checkpoint at optimizer step s holds
  state: the TrainState pytree (step, params, optimizer state, RNG) as arrays, restored with the
         shardings of a template state (so a resumed run lands on the same mesh layout);
  meta:  JSON — the data-mixer position (DataMixer.state_dict), the rollout-step counter, the non-finite
         counters, and the number of metrics.jsonl lines written up to this checkpoint (a resumed run
         truncates the file there, so no line is lost or duplicated).
Orbax writes into a temporary directory and renames it when complete, so a run killed mid-save leaves
the previous checkpoint as the latest one. A LoRA run's state holds only the adapters (train/lora_state.py):
its checkpoints are adapter-only, and the frozen base is read from model_path again on resume and export.
"""

from __future__ import annotations

import logging
import os
from typing import Any

import jax


class _QuietOrbax(logging.Filter):
    """Drops orbax's INFO chatter (a dozen lines per save) from the console; its warnings still show."""

    def filter(self, record: logging.LogRecord) -> bool:
        return record.levelno >= logging.WARNING or "/orbax/" not in record.pathname.replace("\\", "/")


logging.getLogger("absl").addFilter(_QuietOrbax())


def _ocp() -> Any:
    import orbax.checkpoint as ocp

    return ocp


class Checkpointer:
    """Save / restore of (state, meta) under workdir/checkpoints.

    Args:
      workdir: the run directory.
      keep: last K checkpoints kept (config.checkpoint.keep).
    """

    def __init__(self, workdir: str | os.PathLike, keep: int):
        self.directory = os.path.join(os.path.abspath(os.fspath(workdir)), "checkpoints")
        self.keep = int(keep)
        self._manager = None

    @property
    def manager(self) -> Any:
        """The orbax CheckpointManager, built (and orbax imported) on first use.

        Deferred: orbax and tensorstore add ≈30 MB of resident memory, which a fresh run does not need
        before its first save, while its first steps compile (the process's memory peak).
        """
        if self._manager is None:
            ocp = _ocp()
            options = ocp.CheckpointManagerOptions(
                max_to_keep=self.keep, create=True, enable_async_checkpointing=False
            )
            self._manager = ocp.CheckpointManager(
                self.directory, options=options, item_names=("state", "meta")
            )
        return self._manager

    def latest_step(self) -> int | None:
        """The newest complete checkpoint's step, or None."""
        if self._manager is None and not (os.path.isdir(self.directory) and os.listdir(self.directory)):
            return None  # nothing on disk: no need to load orbax to know
        return self.manager.latest_step()

    def all_steps(self) -> list[int]:
        """Steps of every kept checkpoint, oldest first."""
        return sorted(self.manager.all_steps())

    def save(self, step: int, state: Any, meta: dict[str, Any]) -> None:
        """Writes a checkpoint (blocking until it is complete on disk).

        Args:
          step: optimizer step (the checkpoint's name).
          state: TrainState.
          meta: JSON-serialisable run metadata.
        """
        ocp = _ocp()
        self.manager.save(
            int(step),
            args=ocp.args.Composite(state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)),
            force=True,
        )
        self.manager.wait_until_finished()

    def restore(self, template: Any, step: int | None = None) -> tuple[Any, dict[str, Any]]:
        """Restores (state, meta) into the structure, dtypes and shardings of `template`.

        Args:
          template: a TrainState of the right shapes (e.g. the freshly initialised one).
          step: which checkpoint; None = the latest.

        Returns:
          (state, meta).

        Raises:
          FileNotFoundError: no checkpoint in the directory.
        """
        step = self.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"no checkpoint under {self.directory}")
        abstract = jax.tree.map(
            lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=getattr(x, "sharding", None)), template
        )
        ocp = _ocp()
        out = self.manager.restore(
            int(step),
            args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore()),
        )
        return out["state"], dict(out["meta"])

    def close(self) -> None:
        """Waits for pending writes and releases the manager."""
        if self._manager is not None:
            self._manager.wait_until_finished()
            self._manager.close()


def export_checkpoint(run_dir: str | os.PathLike, out_dir: str | os.PathLike, step: int | None = None) -> str:
    """Writes the policy of a run's checkpoint as an HF directory (for evaluation of any checkpoint).

    The run's config.json names the base model (`model_path`); its architecture, tokenizer and processor
    files are reused, and the checkpoint's parameters replace the weights. A LoRA run's checkpoint holds the
    adapters only: they are attached to the base (config.json's optim.lora) and merged into its kernels.

    Args:
      run_dir: a GRPO/SFT workdir (holding config.json and checkpoints/).
      out_dir: where to write the HF directory.
      step: which checkpoint; None = the latest.

    Returns:
      out_dir.

    Raises:
      FileNotFoundError: no config.json / checkpoint in run_dir, or its base model is missing.
      ValueError: the checkpoint's parameters do not fit the base model's structure.
    """
    import json

    from flax import nnx

    from navimaster_jax.models import lora
    from navimaster_jax.models.loading import export_hf, load_pretrained
    from navimaster_jax.train.lora_state import lora_config_of

    run_dir = os.path.abspath(os.fspath(run_dir))
    cfg_path = os.path.join(run_dir, "config.json")
    if not os.path.isfile(cfg_path):
        raise FileNotFoundError(f"{run_dir}: no config.json (not a training workdir)")
    with open(cfg_path) as f:
        run_config = json.load(f)
    model_path = run_config.get("model_path")
    if not model_path or not os.path.isdir(model_path):
        raise FileNotFoundError(
            f"{cfg_path}: model_path {model_path!r} (the run's base model) is not a directory"
        )
    ocp = _ocp()
    manager = ocp.CheckpointManager(os.path.join(run_dir, "checkpoints"), item_names=("state", "meta"))
    step = manager.latest_step() if step is None else int(step)
    if step is None or step not in manager.all_steps():
        raise FileNotFoundError(f"{run_dir}/checkpoints: no checkpoint {'at all' if step is None else step}")
    restored = manager.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore()))["state"]
    manager.close()

    def strip(tree):  # orbax stores each nnx Variable as {"value": array}
        if isinstance(tree, dict):
            if set(tree) == {"value"}:
                return tree["value"]
            return {k: strip(v) for k, v in tree.items()}
        return tree

    model, config = load_pretrained(model_path)
    lora_config = lora_config_of(run_config)
    if lora_config is not None:  # the adapters' values come from the checkpoint below
        lora.attach(model, lora_config, nnx.Rngs(0))
    graphdef, state = nnx.split(model)
    params = strip(restored["params"])
    want = len(jax.tree.leaves(state if lora_config is None else nnx.state(model, lora.LoraParam)))
    if len(jax.tree.leaves(params)) != want:  # e.g. a LoRA checkpoint of other target modules
        raise ValueError(
            f"{run_dir}/checkpoints/{step}: {len(jax.tree.leaves(params))} parameter arrays, the run's model "
            f"({model_path}{', LoRA' if lora_config else ''}) has {want}"
        )
    try:
        nnx.replace_by_pure_dict(state, params)
    except (KeyError, ValueError, TypeError) as err:
        raise ValueError(f"{run_dir}/checkpoints/{step}: parameters do not fit {model_path}: {err}") from None
    export_hf(nnx.merge(graphdef, state), config, out_dir, source_dir=model_path)
    return os.fspath(out_dir)
