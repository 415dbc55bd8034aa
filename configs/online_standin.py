r"""Online multi-turn GRPO on the CPU stand-in (issue #16): the policy acts in our simulators, GiGPO credits.

    python experiments/grpo.py --config=configs/online_standin.py --workdir=runs/online
    python experiments/grpo.py --config=configs/online_standin.py:quick --workdir=/tmp/online_quick
    python experiments/grpo.py --config=configs/online_standin.py:quick,online.advantage.mode=episode \
        --workdir=/tmp/online_episode

Starts from the shipped base (assets/base_standin, configs/standin.py SHIPPED_BASE: the [science] base, its
compact prompt style), no dataset: every rollout step draws `online.groups_per_rollout` tasks from the
simulators (half GUI phone tasks of every kind at 0.2× of 1080×2400 = 216×480, half ObjectNav episodes in
the stand-in's two-room houses at 448×252) and runs G = 5 episodes of each in lockstep, the expert replanned
at every reached state for the step reward; advantages are GiGPO's (episode groups plus anchor-state step
groups). One optimizer step per rollout step over all the turns taken (train/online_loop.py). The reward is
configs/standin.py's (θd = 70 px on these frames, θh = 1 m), without a KL term (β = 0, as the stand-in).

Expected (not yet measured on a quiet machine): the default runs 50 steps; metrics.jsonl holds
online/success/{gui,embodied}, online/episode_length/{gui,embodied}, reward/*, time/online/per_turn/* per
step. `quick` runs 2 steps of 2 short groups (a smoke run: its numbers mean nothing); `tiny` is the
tests' setting (give model_path: a tiny stand-in declared compact, tests/test_online_train.py). The workdir is an offline run's: config.json,
metrics.jsonl, tensorboard/, checkpoints/ (exact resume), export/, and filmstrips/ (one sampled episode
per domain every 10 rollout steps).

Offline then online (the paper's model fine-tuned online): the knob `from_offline=<workdir>` starts from an
offline GRPO run's export (`<workdir>/export`, or `<workdir>` itself when it is an exported model), e.g.

    python experiments/standin.py --config=configs/standin.py:base --workdir=runs/offline   # `make run`
    python experiments/grpo.py --config=configs/online_standin.py:from_offline=runs/offline/grpo \
        --workdir=runs/offline_then_online

The start must carry the base's compact prompt style (an offline run from the shipped base does); the
trainer refuses another style (models/policy.py load_weights).

Config argument: a preset ("", "quick", "tiny"), then typed key=value pairs ("quick,seed=3",
"online.advantage.mode=step", "online.gui_fraction=1.0", "from_offline=runs/offline").
"""

import importlib.util
import os

import ml_collections

from navimaster_jax import schema
from navimaster_jax.envs.embodied.presets import standin_embodied
from navimaster_jax.train.config import TrainConfig, default_config

PRESETS = ("", "quick", "tiny")
_HERE = os.path.dirname(os.path.abspath(__file__))


def offline_export(workdir: str) -> str:
    """The exported model an online run starts from: `workdir/export` of a finished offline trainer run, or
    `workdir` itself when it is an exported model (it holds config.json)."""
    for path in (os.path.join(workdir, "export"), workdir):
        if os.path.isfile(os.path.join(path, "config.json")):
            return os.path.abspath(path)
    raise ValueError(
        f"configs/online_standin.py: from_offline={workdir!r} is neither a finished trainer workdir (no "
        f"{os.path.join(workdir, 'export', 'config.json')}) nor an exported model (no config.json)"
    )


def _from_offline(c: ml_collections.ConfigDict, workdir: str) -> None:
    c.model_path = offline_export(workdir)


KNOBS = {"from_offline": _from_offline}


def _standin():
    # The sibling config by path (config files are loaded by path, so `configs` need not be importable).
    spec = importlib.util.spec_from_file_location("_online_standin", os.path.join(_HERE, "standin.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def get_config(arg: str = "") -> ml_collections.ConfigDict:
    """Args: a preset ("" the main online job, "quick" a smoke run, "tiny" tests), then typed key=value pairs."""
    preset, pairs = schema.split_arg(arg, PRESETS, "configs/online_standin.py")
    quick, tiny = preset == "quick", preset == "tiny"
    st = _standin()
    c = default_config()
    c.seed = 0
    c.model_path = "" if tiny else st.SHIPPED_BASE  # tiny: the tests write the tiny stand-in
    c.dtype = "float32"
    c.param_dtype = "float32"
    c.total_steps = 2 if quick or tiny else 50

    o = c.online
    o.enabled = True
    o.group_size = 2 if tiny else 5  # G episodes per task
    o.max_turns = 2 if tiny else 3 if quick else 10  # the GUI tasks need 2-8 expert steps
    o.groups_per_rollout = 2 if quick or tiny else 4
    o.gui_fraction = 0.5
    o.advantage.mode = "gigpo"
    o.filmstrip_every_steps = 1 if quick or tiny else 10  # workdir/filmstrips/rollout_<r>_<domain>.png
    o.gui.update(scale=0.12 if tiny else st.GUI_SCALE, resolutions=((1080, 2400),), p_start_in_app=0.3)
    wh = (130, 288) if tiny else st.EMBODIED_WH  # tiny: the GUI frame's size, so one image grid compiles
    o.embodied.update(standin_embodied(*wh, episodes_per_scene=1 if tiny else 4))
    if tiny:
        o.embodied.scene.cols = 1  # one room: a cheap scene and grid

    # The base's compact prompts: ≈140 image tokens + the template + a few history lines (oldest dropped).
    # tiny: one bucket (one compile per function); its 130×288 GUI prompt is ≈180 tokens.
    c.data.max_prompt_length = 256 if tiny else 384
    c.data.prompt_buckets = (256,) if tiny else (256, 384)
    c.rollout.max_new_tokens = 8 if tiny else 32  # the base answers with an empty think block + the action
    c.rollout.temperature = 1.0

    c.reward.theta_d = st.THETA_D
    c.objective.beta = 0.0  # no reference forward on CPU (as configs/standin.py)
    c.optim.learning_rate = 1e-3 if tiny else 1e-4
    c.optim.schedule = "constant"
    c.optim.weight_decay = 0.0
    # Offline fields the online loop does not read: prompts_per_rollout / prompts_per_update.
    c.train.micro_batch_size = 4 if tiny else 20  # turn rows per micro-batch (the update's padded unit)
    c.train.remat = False

    c.checkpoint.every_steps = 1 if tiny else 10
    c.checkpoint.keep = 2
    c.log.text_every_steps = 1 if tiny else 10
    c.log.progress_bar = not tiny
    return schema.apply_arg(c, pairs, TrainConfig, knobs=KNOBS, where="configs/online_standin.py")
