r"""Base pretraining of the CPU stand-in (`make base`, workflows/base.py): a random stand-in → a base that sees.

    python experiments/base.py --config=configs/base.py --root=runs/base
    python experiments/base.py --config=configs/base.py:tiny --root=/tmp/base_tiny     # the test setting
    python experiments/base.py --config=configs/base.py:small --root=runs/base         # a quick look

The corpus is drawn from our simulators only (no downloads): GUI element grounding ('Click "Wi-Fi".' on
random screens of random phones) and expert next actions at two screenshot scales (0.16, 0.2) of 1080×2400
and 1080×1920 phones, embodied pointing ("Point at the sofa.", free floor beside an object) and ObjectNav /
waypoint moveto steps at three camera frames (448×252, 336×252, 252×336). Answers are
`<think></think><answer>[…]</answer>` (empty thoughts), prompts are the compact style (data/prompts.py).
The result is ROOT/<preset>-<fingerprint>/model with report.json (held-out grounding success per task
family at θd = 70 px); a rerun with the same config reuses it.
"""

import ml_collections

from navimaster_jax import schema
from navimaster_jax.envs.embodied.presets import standin_embodied
from navimaster_jax.workflows.base import BaseConfig

PRESETS = ("", "small", "tiny")


def get_config(arg: str = "") -> ml_collections.ConfigDict:
    """Args: a preset ("" the shipped base, "small" a quick look, "tiny" tests), then typed key=value pairs."""
    preset, pairs = schema.split_arg(arg, PRESETS, "configs/base.py")
    small, tiny = preset == "small", preset == "tiny"
    c = schema.to_config_dict(BaseConfig())
    c.preset = "tiny" if tiny else "standin"
    c.prompt_style = "compact"
    c.gui.update(resolutions=((1080, 2400),) if tiny else ((1080, 2400), (1080, 1920)))
    # tiny: small frames (130×288 GUI, 112² camera) keep its prompts within 256 tokens, half the suite's time
    c.gui_scales = (0.12,) if tiny else (0.16, 0.2)  # × 2 phones: 4 GUI frames (each is one compile)
    c.embodied.update(standin_embodied(448, 252, episodes_per_scene=4))
    c.embodied_sizes = ((112, 112),) if tiny else ((448, 252), (336, 252), (252, 336))
    if tiny:
        n = {"gui_grounding": 24, "gui_sim": 2, "embodied_affordance": 16, "embodied_objectnav": 1}
        h = {"gui_grounding": 8, "embodied_affordance": 8, "embodied_objectnav": 1}
    elif small:
        n = {"gui_grounding": 1500, "gui_sim": 60, "embodied_affordance": 900, "embodied_objectnav": 60}
        h = {"gui_grounding": 150, "embodied_affordance": 150, "embodied_objectnav": 25}
    else:
        n = {"gui_grounding": 4500, "gui_sim": 200, "embodied_affordance": 3000, "embodied_objectnav": 200,
             "embodied_waypoints": 100}  # fmt: skip
        h = {"gui_grounding": 300, "embodied_affordance": 300, "embodied_objectnav": 50}
    c.train_sources, c.heldout_sources = n, h
    c.thought_words = 0
    c.max_prompt_length = 256 if tiny else 384
    # tiny: one bucket, so each frame size is one compile (with (128, 256) the embodied prompts split over
    # both: 3 compiles; measured alone, optimised XLA: 75.6 → 66.3 s for the tiny build, the same learning)
    c.prompt_buckets = (256,) if tiny else (256, 384)
    t = c.pretrain
    t.steps = 160 if tiny else 600 if small else 2500
    t.batch_size = 8 if tiny else 16
    t.learning_rate = 5e-3 if tiny else 3e-3  # tiny: 160 steps reach the format (measured; 80 did not)
    t.warmup_steps = 3 if tiny else 50
    t.max_target_length = 48
    t.log_every = 10 if tiny else 50
    t.checkpoint_every = None if tiny else 100  # `make base` resumes an interrupted pretraining
    t.prompt_gradient = True  # the vision tower and the image tokens must learn
    c.theta_d = 70.0
    c.eval_samples = None
    c.eval_batch_size = 8 if tiny else 16
    c.eval_max_new_tokens = 32
    return schema.apply_arg(c, pairs, BaseConfig, where="configs/base.py")
