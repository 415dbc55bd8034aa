"""Simulator settings shared by configs: the CPU stand-in's embodied world (`configs/standin.py` trains in
it, `configs/eval_standin.py` evaluates on held-out scenes of the same kind)."""

from __future__ import annotations


def standin_embodied(width: int = 448, height: int = 252, *, episodes_per_scene: int = 3) -> dict:
    """The `config.embodied` settings (data/collect_config.EmbodiedConfig fields) of the CPU stand-in.

    Args:
      width, height: camera frame size in pixels.
      episodes_per_scene: consecutive episodes drawn in one scene.

    Returns:
      A plain nested dict; config files `update` their schema-built `embodied` block with it.
    """
    return {
        "camera": {"width": width, "height": height, "hfov_deg": 90.0, "camera_height": 1.25,
                   "base_pitch_deg": 25.0, "pitch_step_deg": 30.0, "max_pitch_deg": 85.0},
        "scene": {"rows": 1, "cols": 2, "room_size": (3.5, 5.0), "objects_per_room": (2, 4), "max_boxes": 48},
        "nav": {"cell_size": 0.1, "agent_radius": 0.18, "agent_height": 1.5},
        "episode": {"step_length": 1.5, "view_radius": 1.0, "min_geodesic": 1.5, "affordance_min_pixels": 0.004},
        "visual_target": {"max_view_actions": 4, "min_move": 0.3},
        "episodes_per_scene": episodes_per_scene,
        "max_attempts": 8,
    }  # fmt: skip
