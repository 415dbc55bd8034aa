r"""Trajectory collection from the procedural embodied simulator (and, once registered, the GUI sources).

    python experiments/collect_trajectories.py --config=configs/collect.py --out=data/embodied
    python experiments/collect_trajectories.py --config=configs/collect.py:quick --out=/tmp/emb_quick

The default collects 1000 ObjectNav, 250 waypoint-following and 1000 affordance episodes at 1280×720
(the paper's θd = 200 px is defined on frames of at least 1280×720). Measured on the 2-core CPU: 8 episodes
(42 steps) in 24 s, i.e. ≈3 s per episode, ≈2 h for the default; the dataset stores float32 .npy depth,
≈3.6 MB per step, so the default (≈12k steps) needs ≈45 GB of disk. `quick` collects 3 episodes per
source at 320×180 in about 10 s. Rerunning the same command resumes: episodes already in --out are
skipped, never duplicated. At the end a table of step counts per action type is printed.

Overrides: `--config.sources.embodied_affordance=100`, `--config.embodied.camera.width=1920`,
`--config.embodied.episode.step_length=1.0`, `--config.seed=1`.
"""

import ml_collections


def get_config(arg: str = "") -> ml_collections.ConfigDict:
    """Args: "" (full) or "quick" (a handful of episodes per source, small frames)."""
    quick = arg == "quick"
    if arg not in ("", "quick"):
        raise ValueError(f"configs/collect.py: unknown arg {arg!r}; use '' or 'quick'")
    c = ml_collections.ConfigDict()
    c.seed = 0
    n = 3 if quick else None
    c.sources = ml_collections.ConfigDict(
        {
            "embodied_objectnav": n or 1000,
            "embodied_waypoints": n or 250,
            "embodied_affordance": n or 1000,
        }
    )
    c.embodied = ml_collections.ConfigDict()
    c.embodied.camera = ml_collections.ConfigDict(
        {
            "width": 320 if quick else 1280,
            "height": 180 if quick else 720,
            "hfov_deg": 90.0,
            "camera_height": 1.25,
            "base_pitch_deg": 25.0,
            "pitch_step_deg": 30.0,
            "max_pitch_deg": 85.0,
        }
    )
    c.embodied.scene = ml_collections.ConfigDict(
        {
            "rows": 1 if quick else 2,
            "cols": 2,
            "room_size": (3.5, 5.0),
            "objects_per_room": (2, 4),
            "max_boxes": 48,
        }
    )
    c.embodied.nav = ml_collections.ConfigDict({"cell_size": 0.1, "agent_radius": 0.18, "agent_height": 1.5})
    c.embodied.episode = ml_collections.ConfigDict(
        {
            "step_length": 1.5,
            "view_radius": 1.0,
            "min_geodesic": 1.5 if quick else 2.0,
            "affordance_min_pixels": 0.004,
        }
    )
    c.embodied.visual_target = ml_collections.ConfigDict({"max_view_actions": 4, "min_move": 0.3})
    c.embodied.episodes_per_scene = 3 if quick else 4
    c.embodied.max_attempts = 8
    return c
