r"""Trajectory collection: the embodied simulator, the GUI simulator and GUI dataset directories, with thoughts.

    python experiments/collect_trajectories.py --config=configs/collect.py --out=data/mixed
    python experiments/collect_trajectories.py --config=configs/collect.py:quick --out=/tmp/mixed_quick

The default collects 1000 ObjectNav, 250 waypoint-following and 1000 affordance episodes at 1280×720
(the paper's θd = 200 px is defined on frames of at least 1280×720) and 1000 GUI-simulator episodes at
1080×2400, each step with a template reasoning thought. Measured on the 2-core CPU: ≈3 s per embodied
episode (≈2 h for the default); depth is stored as 16-bit millimetre PNGs. `quick` collects 3 episodes per
source (embodied at 320×180, GUI at 0.25× scale) in well under a minute. Rerunning the same command
resumes: episodes already in --out are skipped, never duplicated. At the end a table of step counts per
action type and domain is printed.

GUI datasets on disk: `--config.sources.gui_odyssey=500 --config.gui_odyssey.root=/data/GUI-Odyssey
--config.gui_odyssey.split=random:train`, `--config.sources.android_control=500
--config.android_control.path=/data/ac.jsonl --config.android_control.mode=high`. Thoughts from an
OpenAI-compatible server: `--config.thoughts.generator=openai --config.thoughts.openai.base_url=...
--config.thoughts.openai.model=gpt-4o --config.thoughts.openai.api_key_env=OPENAI_API_KEY
--config.thoughts.openai.cache_dir=/data/thought_cache` (`none` writes empty thoughts).

Overrides: `--config.sources.embodied_affordance=100`, `--config.embodied.camera.width=1920`,
`--config.embodied.episode.step_length=1.0`, `--config.gui.scale=0.5`, `--config.seed=1`.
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
            "gui_sim": n or 1000,
            "gui_odyssey": 0,  # set a count and gui_odyssey.root to read a GUI-Odyssey copy
            "android_control": 0,  # set a count and android_control.path to read an AndroidControl export
        }
    )
    c.gui = ml_collections.ConfigDict({"scale": 0.25 if quick else 1.0, "resolutions": [(1080, 2400)]})
    c.gui_odyssey = ml_collections.ConfigDict({"root": "", "split": "", "on_missing": "raise"})
    c.android_control = ml_collections.ConfigDict({"path": "", "mode": "high", "on_missing": "raise"})
    c.thoughts = ml_collections.ConfigDict(
        {
            "generator": "template",  # template | openai | none
            "seed": 0,
            "openai": ml_collections.ConfigDict(
                {
                    "base_url": "https://api.openai.com/v1",
                    "model": "gpt-4o",
                    "api_key_env": "OPENAI_API_KEY",
                    "cache_dir": "thought_cache",
                }
            ),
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
