"""Training samples from trajectories (paper §3.2: step i of τ is sample i) and history truncation.

A sample is {I, H_i, o_i, h_i, a_i}: the instruction, the (thought, action) history of the earlier steps,
the current observation and depth, and the ground-truth action, plus where it came from. Its prompt is
built by `prompts.build_messages`. The `Sample` type itself lives in `data/trajectory.py` beside Step and
Trajectory (so prompts.py can name it without importing this module) and is re-exported here.

History truncation (appendix E): when the prompt exceeds `max_prompt_length` tokens (7000 in the paper),
drop the fewest OLDEST history steps until it fits. Token counts are monotone in the number of kept steps
(each kept step only adds text), so the longest fitting suffix is found by binary search: O(log n) calls
of the counter instead of n. A sample that does not fit even with no history is rejected and reported,
never cut.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np
from PIL import Image

from navimaster_jax.actions import Domain
from navimaster_jax.data import prompts
from navimaster_jax.data.loaders.common import LoaderError, decode_rgb
from navimaster_jax.data.trajectory import (  # Sample: defined there, re-exported
    EncodedImage,
    Sample,
    Trajectory,
)

DEFAULT_MAX_PROMPT_LENGTH = 7000
CountTokens = Callable[[list[dict[str, Any]]], int]


@dataclasses.dataclass(frozen=True)
class Rejected:
    """A sample that could not be made to fit the prompt budget."""

    key: tuple[str, str, int]
    tokens: int  # prompt length with no history at all
    reason: str


# Embodied episode kinds (Trajectory.meta["task"], as the collection sources write them) → prompt template.
_EMBODIED_TASKS = {"navigation": "navigation", "objectnav": "navigation", "waypoints": "navigation",
                   "affordance": "affordance"}  # fmt: skip


def task_kind(traj: Trajectory) -> str:
    """The prompt template of a trajectory's samples: GUI → "gui"; embodied → "affordance" or "navigation"
    from `traj.meta["task"]` (objectnav and waypoint episodes use the navigation prompt; absent → navigation)."""
    if traj.domain == Domain.GUI:
        return "gui"
    kind = _EMBODIED_TASKS.get(traj.meta.get("task", "navigation"))
    if kind is None:
        raise ValueError(
            f"trajectory {traj.episode_id!r}: meta['task'] must be one of {sorted(_EMBODIED_TASKS)}, "
            f"got {traj.meta.get('task')!r}"
        )
    return kind


def samples_from_trajectory(traj: Trajectory, *, instruction_mode: str | None = None) -> list[Sample]:
    """Step i → sample i with the full history of steps 0..i-1 (and the step's `meta["history_text"]`, a
    source's own history string, as `Sample.history_text`).

    Args:
      traj: the trajectory (thoughts may be "" if not generated yet).
      instruction_mode: "high" (instruction only) or "low" (also the step's `meta["step_instruction"]`);
        None → `traj.meta.get("instruction_mode", "high")`.
    Returns:
      len(traj) samples.
    """
    mode = instruction_mode or traj.meta.get("instruction_mode", "high")
    if mode not in ("high", "low"):
        raise ValueError(f"instruction_mode must be 'high' or 'low', got {mode!r}")
    kind = task_kind(traj)
    pairs = [(s.thought, s.action) for s in traj.steps]
    episode = dict(instruction=traj.instruction, domain=traj.domain, task=kind, source=traj.source,
                   episode_id=traj.episode_id)  # fmt: skip
    out = []
    for i, s in enumerate(traj.steps):
        step_instr = s.meta.get("step_instruction") if mode == "low" else None
        if mode == "low" and not step_instr:
            raise ValueError(
                f"trajectory {traj.episode_id!r} step {i}: low mode needs meta['step_instruction']"
            )
        history = pairs[:i] if kind != "affordance" else []
        text = s.meta.get("history_text") if kind != "affordance" else None  # a parquet row's history column
        step = dict(image=s.image, action=s.action, thought=s.thought, depth=s.depth, target_box=s.target_box,
                    target_mask=s.target_mask, image_file=s.image_file)  # fmt: skip
        out.append(Sample(**episode, **step, history=history, step_index=i, step_instruction=step_instr,
                          history_text=text))  # fmt: skip
    return out


def load_image(sample: Sample) -> Sample:
    """The sample with its observation decoded where it holds only a placeholder of its shape
    (`image_file`: a dataset directory's file, or a parquet row's `EncodedImage`, read with lazy_images);
    other samples as they are.

    Raises:
      LoaderError: a parquet row's bytes do not decode, or decode to another size than their header's
        (names file, row and column).
    """
    source = sample.image_file
    if source is None:
        return sample
    if isinstance(source, EncodedImage):
        image = decode_rgb(source.data, source.where)  # as the eager parquet loader decodes it
        if image.shape != sample.image.shape:
            raise LoaderError(
                f"{source.where}: decodes to {image.shape}, its header said {sample.image.shape}"
            )
    else:
        with Image.open(source) as im:
            image = np.asarray(im.convert("RGB"))  # as DatasetReader decodes it
    return dataclasses.replace(sample, image=image, image_file=None)


def _drop_oldest(sample: Sample, k: int) -> Sample:
    return dataclasses.replace(sample, history=sample.history[k:], history_start=sample.history_start + k)


def truncate_history(
    sample: Sample,
    count_tokens: CountTokens,
    max_prompt_length: int = DEFAULT_MAX_PROMPT_LENGTH,
    *,
    build: Callable[[Sample], list[dict[str, Any]]] = prompts.build_messages,
) -> Sample | Rejected:
    """Drops the fewest oldest history steps so that `count_tokens(build(sample)) <= max_prompt_length`.

    Args:
      sample: the sample with its full history.
      count_tokens: tokens of a message list (e.g. the chat template + image tokens); must not decrease
        when a history step is added.
      max_prompt_length: the budget (paper: 7000).
      build: message builder (default `prompts.build_messages`).
    Returns:
      The sample with the longest fitting history suffix, or a `Rejected` if even no history is too long.
    """
    if max_prompt_length <= 0:
        raise ValueError(f"max_prompt_length must be positive, got {max_prompt_length}")

    def fits(k: int) -> bool:  # k = number of oldest steps dropped
        return count_tokens(build(_drop_oldest(sample, k))) <= max_prompt_length

    n = len(sample.history)
    if fits(0):
        return sample
    if not fits(n):
        tokens = count_tokens(build(_drop_oldest(sample, n)))
        return Rejected(
            sample.key, tokens, f"prompt has {tokens} tokens with no history > {max_prompt_length}"
        )
    lo, hi = 0, n  # invariant: fits(hi) and not fits(lo)
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if fits(mid):
            hi = mid
        else:
            lo = mid
    return _drop_oldest(sample, hi)


def fit_samples(
    samples: Iterable[Sample],
    count_tokens: CountTokens,
    max_prompt_length: int = DEFAULT_MAX_PROMPT_LENGTH,
    *,
    build: Callable[[Sample], list[dict[str, Any]]] = prompts.build_messages,
) -> tuple[list[Sample], list[Rejected]]:
    """`truncate_history` over many samples.

    Returns:
      (kept samples in order, rejected samples with reasons).
    """
    kept: list[Sample] = []
    rejected: list[Rejected] = []
    for s in samples:
        r = truncate_history(s, count_tokens, max_prompt_length, build=build)
        (rejected if isinstance(r, Rejected) else kept).append(r)
    return kept, rejected
