"""The unified action space of GUI and embodied navigation (paper appendix D, plus AndroidControl's
open_app and wait), response parsing, and host-side encoding into fixed-shape arrays for the reward kernel.

Conventions every loader and simulator converts to:
  * Coordinates are pixels of the image the action refers to, x to the right, y down.
  * Scroll `direction` is the CONTENT direction (AndroidControl / AndroidWorld / the NaviMaster evaluator):
    `down` reveals content further down, i.e. the finger moves UP (start_y > end_y). GUI-Odyssey names the
    finger direction and is flipped in its loader.
"""

from __future__ import annotations

import dataclasses
import enum
from typing import NamedTuple

import numpy as np


class ActionType(enum.IntEnum):
    """Action-type ids shared by the encoder, the reward kernel and the metrics."""

    CLICK = 0
    LONG_PRESS = 1
    INPUT_TEXT = 2
    SCROLL = 3
    NAVIGATE_HOME = 4
    NAVIGATE_BACK = 5
    OPEN_APP = 6
    WAIT = 7
    MOVETO = 8
    TURN_LEFT = 9
    TURN_RIGHT = 10
    TURN_AROUND = 11
    LOOK_DOWN = 12
    STOP = 13


NUM_ACTION_TYPES = len(ActionType)
#: JSON names, as the prompts spell them.
ACTION_NAMES: dict[ActionType, str] = {t: t.name.lower() for t in ActionType}
GUI_ACTIONS = frozenset(
    {
        ActionType.CLICK,
        ActionType.LONG_PRESS,
        ActionType.INPUT_TEXT,
        ActionType.SCROLL,
        ActionType.NAVIGATE_HOME,
        ActionType.NAVIGATE_BACK,
        ActionType.OPEN_APP,
        ActionType.WAIT,
    }
)
EMBODIED_ACTIONS = frozenset(set(ActionType) - GUI_ACTIONS)
#: Types whose grounding is a point on the image.
POINT_ACTIONS = frozenset({ActionType.CLICK, ActionType.LONG_PRESS, ActionType.MOVETO})


class Direction(enum.IntEnum):
    """Scroll direction (content direction, see the module docstring). 0 means none/unknown."""

    NONE = 0
    UP = 1
    DOWN = 2
    LEFT = 3
    RIGHT = 4


class Domain(enum.IntEnum):
    GUI = 0
    EMBODIED = 1


class ParseStatus(enum.IntEnum):
    """Outcome of parsing a model response; only OK earns the format reward."""

    OK = 0
    NO_TAGS = 1
    BAD_JSON = 2
    UNKNOWN_ACTION = 3
    MISSING_FIELD = 4
    BAD_COORDINATE = 5


class RewardInputs(NamedTuple):
    """Fixed-shape arrays the reward kernel consumes: B prompts (ground truth) × G rollouts (predictions).

    Everything is numpy on the host; padding slots have `valid=False` / `prompt_valid=False` and score 0.
    Depth values are read on the host from the step's depth map at the predicted and true points (0 for GUI
    screenshots, whose depth map is all zero, and for points outside the image), so the kernel never
    indexes a variable-size image.
    """

    # predictions, (B, G)
    valid: np.ndarray  # bool: a real rollout (not padding)
    format_ok: np.ndarray  # bool: ParseStatus.OK
    pred_type: np.ndarray  # int32 ActionType, -1 when unparsed
    pred_point: np.ndarray  # float32 (B, G, 2): point / start point, 0 when absent
    pred_end: np.ndarray  # float32 (B, G, 2): scroll end point, 0 when absent
    pred_has_point: np.ndarray  # bool
    pred_has_end: np.ndarray  # bool
    pred_direction: np.ndarray  # int32 Direction (given, or derived from start/end)
    pred_text_match: np.ndarray  # bool: input_text token-F1 > 0.5 / open_app name match vs ground truth
    pred_depth: np.ndarray  # float32: depth at pred_point (metres)
    pred_end_depth: np.ndarray  # float32: depth at pred_end
    # ground truth, (B,)
    prompt_valid: np.ndarray  # bool
    gt_type: np.ndarray  # int32 ActionType
    gt_point: np.ndarray  # float32 (B, 2)
    gt_end: np.ndarray  # float32 (B, 2)
    gt_has_point: np.ndarray  # bool
    gt_has_end: np.ndarray  # bool
    gt_direction: np.ndarray  # int32 Direction
    gt_depth: np.ndarray  # float32
    gt_end_depth: np.ndarray  # float32
    image_size: np.ndarray  # float32 (B, 2): (width, height) of the frame the coordinates live in
    domain: np.ndarray  # int32 Domain


@dataclasses.dataclass(frozen=True)
class Action:
    """One action of the unified space.

    Attributes:
      type: the action type.
      point: (x, y) pixel for click / long_press / moveto / input_text (optional) / scroll start.
      end_point: (x, y) scroll end point, when the scroll is given as start/end.
      direction: scroll direction (content direction), when given (or derivable from start/end).
      text: typed text for input_text, app name for open_app.
    """

    type: ActionType
    point: tuple[float, float] | None = None
    end_point: tuple[float, float] | None = None
    direction: Direction = Direction.NONE
    text: str | None = None
