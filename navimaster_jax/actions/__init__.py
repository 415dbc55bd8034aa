"""The unified action space of GUI and embodied navigation, its JSON, and the model-response parser.

  * `space`: the vocabulary (ActionType, Direction, Domain), the validated `Action` value and its canonical
    text (`to_dict` / `to_answer` / `to_json`), `direction_from_swipe`, and `to_model_frame` /
    `to_original_frame` between the resized image the model sees and the original one.
  * `codec`: `action_from_dict` / `action_from_json`, decoding trusted records (errors name the field).
  * `parser`: `parse_response`, model text → ParsedResponse(status, action, think, answer), never raises.

The encoding of parsed rollouts for the reward kernel is `navimaster_jax.rewards.inputs`.
"""

from navimaster_jax.actions.codec import action_from_dict, action_from_json
from navimaster_jax.actions.parser import (
    MAX_ANSWER_CHARS,
    PARSERS,
    ParsedResponse,
    ParseStatus,
    in_original_frame,
    parse_response,
    register_parser,
)
from navimaster_jax.actions.space import (
    ACTION_NAMES,
    EMBODIED_ACTIONS,
    GUI_ACTIONS,
    NUM_ACTION_TYPES,
    POINT_ACTIONS,
    Action,
    ActionType,
    Direction,
    Domain,
    direction_from_swipe,
    to_model_frame,
    to_original_frame,
)

__all__ = [
    "ACTION_NAMES",
    "EMBODIED_ACTIONS",
    "GUI_ACTIONS",
    "MAX_ANSWER_CHARS",
    "NUM_ACTION_TYPES",
    "PARSERS",
    "POINT_ACTIONS",
    "Action",
    "ActionType",
    "Direction",
    "Domain",
    "ParseStatus",
    "ParsedResponse",
    "action_from_dict",
    "action_from_json",
    "direction_from_swipe",
    "in_original_frame",
    "parse_response",
    "register_parser",
    "to_model_frame",
    "to_original_frame",
]
