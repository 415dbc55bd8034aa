"""The unified trajectory τ = {I, (o_i, t_i, a_i)} for GUI and embodied navigation (paper §3.1).

One type for both domains; `Sample` (step i of τ with its history H_i, paper §3.2) is built from it by
`data/samples.py`. Images are uint8 RGB arrays (H, W, 3) in memory; depth maps are float32 metres
(H, W) (embodied only; GUI steps carry None and the reward treats the depth as all zero). Coordinates in
actions and targets are pixels of that step's observation (the original frame, see DESIGN.md).

The on-disk format (JSONL + PNG/.npy, streaming reader, appending writer) lives in `data/dataset.py`.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import numpy as np

from navimaster_jax.actions import Action, Domain


class EncodedImage(NamedTuple):
    """A parquet row's observation kept encoded (PNG / JPEG bytes) until a prompt needs its pixels.

    Attributes:
      data: the encoded bytes.
      where: "<file> row <i>: column 'image'", named if the bytes cannot be decoded.
    """

    data: bytes
    where: str


@dataclasses.dataclass
class Step:
    """One step (o_i, t_i, a_i) with its metadata.

    Attributes:
      image: observation o_i, uint8 (H, W, 3).
      action: the ground-truth action a_i, coordinates in pixels of `image`.
      thought: reasoning thought t_i ("" until generated).
      depth: metric depth map h_i, float32 (H, W), or None (GUI screenshots: treated as zeros).
      target_box: ground-truth element box (x0, y0, x1, y1) in pixels, where known (GUI).
      target_mask: ground-truth region mask bool (H, W), where known (affordance samples).
      meta: free-form JSON-serialisable metadata (source ids, pose, step index in the source, ...).
      image_file: where the pixels are when `image` is only a placeholder of their shape (lazy_images): the
        file of a dataset directory's observation, or a parquet row's encoded bytes (`EncodedImage`);
        `samples.load_image` decodes them. Else None.
    """

    image: np.ndarray
    action: Action
    thought: str = ""
    depth: np.ndarray | None = None
    target_box: tuple[float, float, float, float] | None = None
    target_mask: np.ndarray | None = None
    meta: dict[str, Any] = dataclasses.field(default_factory=dict)
    image_file: str | EncodedImage | None = None

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) of the observation."""
        return int(self.image.shape[1]), int(self.image.shape[0])


@dataclasses.dataclass
class Trajectory:
    """τ = {I, (o_0, t_0, a_0), …, (o_n, t_n, a_n)}.

    Attributes:
      instruction: the user instruction I.
      domain: Domain.GUI or Domain.EMBODIED.
      steps: the steps in order.
      source: where it came from ("gui_sim", "gui_odyssey", "android_control", "embodied_sim", ...).
      episode_id: unique id within the source; (source, episode_id) is the dataset key.
      meta: free-form JSON-serialisable metadata (scene seed, target category, app, task kind, ...).
    """

    instruction: str
    domain: Domain
    steps: list[Step]
    source: str
    episode_id: str
    meta: dict[str, Any] = dataclasses.field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.steps)


@dataclasses.dataclass
class Sample:
    """One training / evaluation sample.

    Attributes:
      instruction: user instruction I (AndroidControl: the goal).
      history: H_i = [(t_0, a_0), …, (t_{i-1}, a_{i-1})], possibly without its oldest steps (truncation).
      image: o_i, uint8 (H, W, 3).
      action: a_i, the ground truth (pixels of `image`).
      domain: Domain.GUI or Domain.EMBODIED.
      task: "gui", "navigation" or "affordance" (picks the prompt template).
      source, episode_id, step_index: where it came from (step i of that trajectory).
      thought: t_i, the step's own thought (not shown in the prompt).
      depth: h_i float32 (H, W) or None (GUI: treated as zeros).
      target_box, target_mask: grounding targets, where known.
      step_instruction: the low-level instruction shown with the task (AC-Low), else None.
      history_start: how many oldest history steps truncation dropped (history[0] is step history_start).
      history_text: the source's own history string, shown verbatim before any `history` lines (parquet
        rows carry earlier steps only as text); None when the source has none. Truncation cannot cut it.
      image_file: the observation's file or encoded bytes when `image` is a placeholder of its shape
        (Step.image_file).
    """

    instruction: str
    history: list[tuple[str, Action]]
    image: np.ndarray
    action: Action
    domain: Domain
    task: str
    source: str
    episode_id: str
    step_index: int
    thought: str = ""
    depth: np.ndarray | None = None
    target_box: tuple[float, float, float, float] | None = None
    target_mask: np.ndarray | None = None
    step_instruction: str | None = None
    history_start: int = 0
    history_text: str | None = None
    image_file: str | EncodedImage | None = None

    @property
    def key(self) -> tuple[str, str, int]:
        """(source, episode_id, step_index)."""
        return self.source, self.episode_id, self.step_index
