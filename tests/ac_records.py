"""AndroidControl records in the exported-JSON form, shared by the loader and collection tests."""

from __future__ import annotations

import base64
import io
import json

import numpy as np
from PIL import Image

W, H = 200, 400  # screenshot size of the fixtures (a phone aspect)


def b64png(value, w=W, h=H):
    buf = io.BytesIO()
    Image.fromarray(np.full((h, w, 3), value, np.uint8)).save(buf, format="PNG")
    return base64.b64encode(buf.getvalue()).decode()


def ac_episode(eid, actions, shots=None):
    n = len(actions) + 1
    return {
        "episode_id": eid,
        "goal": f"goal {eid}",
        "screenshots": shots if shots is not None else [b64png(i) for i in range(n)],
        "screenshot_widths": [W] * n,
        "screenshot_heights": [H] * n,
        "actions": [json.dumps(a) if i % 2 == 0 else a for i, a in enumerate(actions)],  # strings and objects
        "step_instructions": [f"instr {i}" for i in range(len(actions))],
        "accessibility_trees": ["ignored"] * n,
    }


AC_ACTIONS = [
    {"action_type": "open_app", "app_name": "Clock"},
    {"action_type": "click", "x": 54, "y": 221},
    {"action_type": "scroll", "direction": "down"},
    {"action_type": "input_text", "text": "Gym"},
    {"action_type": "long_press", "x": 1, "y": 2},
    {"action_type": "wait"},
    {"action_type": "navigate_back"},
    {"action_type": "navigate_home"},
    {"action_type": "type", "text": "hi", "x": 5, "y": 6},
]
