"""Training pools: every sample of some dataset roots, history-truncated, by domain; and the mixer.

`load_pools` reads each root — a dataset directory (data/dataset.py format), or NaviMaster / GUI-R1 parquet
rows (a .parquet file, a directory of them, or PATH@SPLIT: data/loaders/parquet.py) — turns trajectories
into samples with their history (samples.py), truncates each history to `max_prompt_length` tokens by
dropping the fewest oldest steps (appendix E; prompts are measured with the policy's encoder in the frame
the model sees) and pools the samples by domain. `make_mixer` builds the DataMixer of a ratio / size /
stage schedule over them.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Iterator, Sequence
from typing import Any

from navimaster_jax.actions import Domain
from navimaster_jax.data import prompts
from navimaster_jax.data.dataset import INDEX_NAME, read_dataset
from navimaster_jax.data.loaders.common import LoaderError, LoadStats
from navimaster_jax.data.loaders.parquet import is_parquet_source, load_parquet
from navimaster_jax.data.mixing import STAGES, DataMixer
from navimaster_jax.data.samples import Sample, samples_from_trajectory, truncate_history
from navimaster_jax.data.trajectory import Trajectory

POOL_NAMES = {Domain.GUI: "gui", Domain.EMBODIED: "embodied"}


class DataError(ValueError):
    """A dataset root is missing, malformed or yields no usable sample (the message names it)."""


def _trajectories(
    root: str, counts: dict[str, int], scroll_convention: str, lazy: bool
) -> Iterator[Trajectory]:
    """The trajectories of one config.data.dataset_dirs entry: parquet rows or a dataset directory."""
    try:
        parquet = is_parquet_source(root)
    except ValueError as e:  # a malformed PATH@SPLIT
        raise DataError(f"config.data.dataset_dirs: {e}") from None
    if not parquet:
        if not os.path.isdir(root):
            raise DataError(
                f"config.data.dataset_dirs: dataset directory not found: {root} (expected a directory with "
                f"{INDEX_NAME}, a .parquet file, a directory of parquet files or PATH@SPLIT)"
            )
        yield from read_dataset(root, lazy_images=lazy)
        return
    stats = LoadStats()
    try:
        yield from load_parquet(root, scroll_convention=scroll_convention, stats=stats, lazy_images=lazy)
    except (LoaderError, FileNotFoundError) as e:
        raise DataError(f"config.data.dataset_dirs: {e}") from None
    counts["dropped"] += sum(stats.dropped_steps.values())  # rows without a unified action (complete, …)


def load_pools(
    dataset_dirs: Sequence[str],
    encoder: Any,
    *,
    max_prompt_length: int,
    instruction_mode: str | None = None,
    parquet_scroll_convention: str = "content",
    lazy_images: bool = False,
) -> tuple[dict[str, list[Sample]], dict[str, int]]:
    """All samples of the dataset directories, history-truncated, pooled by domain.

    Args:
      dataset_dirs: dataset roots (config.data.dataset_dirs): dataset directories and parquet sources.
      encoder: the policy's PromptEncoder (count_tokens and its image processor measure prompts).
      max_prompt_length: token budget of a prompt (config.data.max_prompt_length).
      instruction_mode: samples_from_trajectory's mode; None = the dataset's default.
      parquet_scroll_convention: load_parquet's scroll_convention for parquet roots.
      lazy_images: dataset directories' observations as placeholders of their shape, decoded by
        `samples.load_image` where a prompt is built (the trainer with several processes); parquet rows keep
        their encoded bytes (data/loaders/parquet.py).

    Returns:
      ({"gui": [...], "embodied": [...]}, counts: trajectories, samples, rejected, dropped (parquet rows
      without a unified action)).

    Raises:
      DataError: no root given, a root missing or malformed (a parquet row names file, row and column), or
        no sample fits.
    """
    if not dataset_dirs:
        raise DataError(
            "config.data.dataset_dirs is empty: give one or more dataset directories or parquet sources"
        )
    pools: dict[str, list[Sample]] = {"gui": [], "embodied": []}
    counts = {"trajectories": 0, "samples": 0, "rejected": 0, "dropped": 0}
    for root in dataset_dirs:
        for traj in _trajectories(root, counts, parquet_scroll_convention, lazy_images):
            counts["trajectories"] += 1
            for s in samples_from_trajectory(traj, instruction_mode=instruction_mode):
                hw = (s.image.shape[0], s.image.shape[1])
                scale = encoder.image_processor.coordinate_map(*hw).scale_xy
                fitted = truncate_history(
                    s,
                    functools.partial(_count, encoder, hw),
                    max_prompt_length,
                    build=functools.partial(prompts.build_messages, scale=scale, style=encoder.prompt_style),
                )
                if not isinstance(fitted, Sample):
                    counts["rejected"] += 1
                    continue
                pools[POOL_NAMES[Domain(fitted.domain)]].append(fitted)
                counts["samples"] += 1
    if counts["samples"] == 0:
        raise DataError(
            f"config.data.dataset_dirs={list(dataset_dirs)}: no usable sample ({counts['trajectories']} "
            f"trajectories, {counts['rejected']} prompts over data.max_prompt_length={max_prompt_length})"
        )
    return pools, counts


def _count(encoder: Any, hw: tuple[int, int], messages: list[dict[str, Any]]) -> int:
    return encoder.count_tokens(messages, [hw])


def make_mixer(
    pools: dict[str, list],
    ratio: tuple[float, float],
    *,
    total: int | None,
    stages: str,
    epochs: int,
    seed: int,
) -> DataMixer:
    """The DataMixer of a run over `pools` (config.data's ratio, N, stage schedule and epochs).

    Raises:
      DataError: the ratio asks for a domain the pools lack, or the mixer refuses the settings.
    """
    gui, emb = ratio
    weights = {"gui": gui, "embodied": emb}
    for name, w in weights.items():
        if w > 0 and not pools[name]:
            raise DataError(
                f"config.data.mix_ratio={gui:g}:{emb:g} asks for {name} samples but "
                f"config.data.dataset_dirs has none"
            )
    try:
        return DataMixer(pools, weights, total=total, stages=STAGES[stages], epochs=epochs, seed=seed)
    except ValueError as e:
        raise DataError(f"config.data: {e}") from None
