r"""Trajectory collection: the embodied simulator, the GUI simulator and GUI dataset directories, with thoughts.

    python experiments/collect_trajectories.py --config=configs/collect.py --out=data/mixed
    python experiments/collect_trajectories.py --config=configs/collect.py:quick --out=/tmp/mixed_quick
    python experiments/collect_trajectories.py --config=configs/collect.py:quick,seed=1 --out=/tmp/quick_1

The default collects 1000 ObjectNav, 250 waypoint-following and 1000 affordance episodes at 1280×720
(the paper's θd = 200 px is defined on frames of at least 1280×720) and 1000 GUI-simulator episodes at
1080×2400, each step with a template reasoning thought. Measured on the 2-core CPU: ≈3 s per embodied
episode (≈2 h for the default); depth is stored as 16-bit millimetre PNGs. `quick` collects 3 episodes per
source (embodied at 320×180, GUI at 0.25× scale) in well under a minute. Rerunning the same command
resumes: episodes already in --out are skipped, never duplicated. At the end a table of step counts per
action type and domain is printed.

The schema is data/collect_config.CollectConfig (every field, its default and its doc); the whole config
is validated before any episode is drawn, and an unknown or bad field ends the run with one line naming
it. After the preset, the config argument takes typed `key=value` pairs for any dotted field
(`:quick,embodied.camera.width=640,thoughts.generator=none`).

GUI datasets on disk: `--config.sources.gui_odyssey=500 --config.gui_odyssey.root=/data/GUI-Odyssey
--config.gui_odyssey.split=random:train`, `--config.sources.android_control=500
--config.android_control.path=/data/ac.jsonl --config.android_control.mode=high` (a count without its
path is refused). Thoughts from an OpenAI-compatible server: `--config.thoughts.generator=openai
--config.thoughts.openai.base_url=... --config.thoughts.openai.model=gpt-4o
--config.thoughts.openai.api_key_env=OPENAI_API_KEY --config.thoughts.openai.cache_dir=/data/thought_cache`
(`none` writes empty thoughts).

Overrides: `--config.sources.embodied_affordance=100`, `--config.embodied.camera.width=1920`,
`--config.embodied.episode.step_length=1.0`, `--config.gui.scale=0.5`, `--config.seed=1`.
"""

import ml_collections

from navimaster_jax import schema
from navimaster_jax.data.collect_config import CollectConfig, default_config

PRESETS = ("", "quick")


def get_config(arg: str = "") -> ml_collections.ConfigDict:
    """Args: a preset ("" full, "quick" a handful of episodes per source at small frames), then typed
    key=value pairs for any dotted field (e.g. "quick,seed=1,gui.scale=0.5")."""
    preset, pairs = schema.split_arg(arg, PRESETS, "configs/collect.py")
    quick = preset == "quick"
    c = default_config()
    c.seed = 0
    n = 3 if quick else None
    c.sources = {
        "embodied_objectnav": n or 1000,
        "embodied_waypoints": n or 250,
        "embodied_affordance": n or 1000,
        "gui_sim": n or 1000,
        "gui_odyssey": 0,  # set a count and gui_odyssey.root to read a GUI-Odyssey copy
        "android_control": 0,  # set a count and android_control.path to read an AndroidControl export
    }
    c.gui.scale = 0.25 if quick else 1.0
    c.gui.resolutions = ((1080, 2400),)
    # gui_odyssey.root / android_control.path stay None (not configured) until a count of their source is set;
    # gui_odyssey.split None = every annotation; android_control.mode = "high"; on_missing = "raise".
    c.thoughts.generator = "template"  # template | openai | None (or "none": empty thoughts)
    c.thoughts.seed = 0
    c.thoughts.openai.cache_dir = "thought_cache"  # the other openai fields: OpenAIChatConfig's defaults

    e = c.embodied
    e.camera.update(
        width=320 if quick else 1280,
        height=180 if quick else 720,
        hfov_deg=90.0,
        camera_height=1.25,
        base_pitch_deg=25.0,
        pitch_step_deg=30.0,
        max_pitch_deg=85.0,
    )
    e.scene.update(
        rows=1 if quick else 2, cols=2, room_size=(3.5, 5.0), objects_per_room=(2, 4), max_boxes=48
    )
    e.nav.update(cell_size=0.1, agent_radius=0.18, agent_height=1.5)
    e.episode.update(
        step_length=1.5, view_radius=1.0, min_geodesic=1.5 if quick else 2.0, affordance_min_pixels=0.004
    )
    e.visual_target.update(max_view_actions=4, min_move=0.3)
    e.episodes_per_scene = 3 if quick else 4
    e.max_attempts = 8
    return schema.apply_arg(c, pairs, CollectConfig, where="configs/collect.py")
