r"""The CPU stand-in main job (`make run`): stand-in model → simulator data → SFT → GRPO → held-out eval.

    python experiments/standin.py --config=configs/standin.py --workdir=runs/standin
    python experiments/standin.py --config=configs/standin.py:quick --workdir=/tmp/standin_quick
    python experiments/standin.py --config=configs/standin.py:quick,reward=sparse --workdir=/tmp/sparse
    python experiments/sft.py --config=configs/standin.py --workdir=runs/standin   # stages 1-3 only
    python experiments/standin.py --config=configs/standin.py:base,pipeline.base_model=runs/base/<fp>/model \
        --workdir=runs/from_base   # GRPO straight from a pretrained base (make base; see _from_base)

From a fresh clone, no downloads: writes the `standin` preset (≈1.9 M parameters, random weights) into
WORKDIR/standin, collects a small mixed dataset from the built-in simulators (GUI expert trajectories at
0.2× of 1080×2400 = 216×480, embodied ObjectNav / waypoint / affordance episodes at 448×252, template
thoughts), a held-out split from other seeds (other GUI worlds, other scenes), runs the SFT warm start
and GRPO, and evaluates greedy decoding on held-out samples before (SFT model) and after GRPO.
Expected: ≈9 minutes on a quiet 2-core CPU (measured from a fresh clone, 2026-12-15: 9 min 3 s with the
venv; the pipeline 468 s: data + SFT 196 s, GRPO 40 steps × 8 prompts 188 s, two held-out evaluations ≈ 84 s);
WORKDIR/results.json and the before/after table. Measured on all 82 held-out samples, greedy: mean reward
0.5889 → 0.6238, parse failures 0.024 → 0.000, grounding success 0.091 → 0.164, step success 0.061 → 0.110;
4 sampled answers per sample: mean reward 0.271 → 0.301, format rate 0.470 → 0.567. On the slower VM of
2026-12-16 (the code before this redesign runs equally slowly there): 19 min 42 s; greedy 0.5867 → 0.6121,
parse failures 0.085 → 0.012, grounding success 0.091 → 0.182 (WORKSPACE.md "Measured figures": one float
bit in SFT step 6, amplified). `quick` runs every stage for a few steps in a few minutes (5 min 51 s on
that VM; a smoke run, its numbers mean nothing). `tiny` is the test setting.

θd for small images. The paper's θd = 200 px is defined on frames of at least 1280×720 (diagonal
1468.6 px), i.e. 13.6 % of the diagonal. The stand-in frames are 216×480 (GUI, diagonal 526 px) and
448×252 (embodied, diagonal 514 px), chosen with nearly equal diagonals so one threshold fits both:
θd = 200 · 520 / 1468.6 ≈ 70.8 → 70 px. θh (metres) does not depend on the image size and stays 1.0.

Overrides: `--config.pipeline.train_sources.gui_sim=80`, `--config.sft.steps=200`, `--config.total_steps=50`,
`--config.reward.theta_d=100`, `--config.pipeline.eval.random_init=True` (also evaluate the random init);
in the config argument, typed pairs: `:reward=sparse` (the variant, with θ̂d = 7 px), `:reward.theta_h=None`
(the depth gate off), `:quick,seed=3`.
"""

import os

import ml_collections

from navimaster_jax import schema
from navimaster_jax.envs.embodied.presets import standin_embodied
from navimaster_jax.workflows.config import StandinConfig, default_config

GUI_SCALE = 0.2
EMBODIED_WH = (448, 252)
THETA_D = 70.0  # 200 px × (520 / 1468.6): see the module docstring
PRESETS = ("", "quick", "tiny", "base")
SPARSE_RADIUS = 7.0  # the paper's θ̂d = 20 px scaled like θd (configs/sweeps.py)
# The base the repo ships (`make base` rebuilds it; assets/base_standin/REBUILD.md): the `base` preset's start.
SHIPPED_BASE = os.path.join(
    os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "assets", "base_standin"
)


def _reward(c: ml_collections.ConfigDict, variant: str) -> None:
    """The `reward=<variant>` knob: the grounding variant with its threshold scaled to these frames."""
    c.reward.variant = variant
    if variant in ("sparse", "hit"):  # hit falls back to [d < θ̂d] on steps without a target box
        c.reward.sparse_radius = SPARSE_RADIUS


KNOBS = {"reward": _reward}


def get_config(arg: str = "") -> ml_collections.ConfigDict:
    """Args: a preset ("" the main job, "quick" a smoke run, "tiny" tests), then typed key=value pairs: the
    knob reward=dense|sparse|stepped|relative or any dotted field (e.g. "quick,reward=sparse,seed=3")."""
    preset, pairs = schema.split_arg(arg, PRESETS, "configs/standin.py")
    quick, tiny = preset == "quick", preset == "tiny"
    c = default_config()
    c.seed = 0
    c.dtype = "float32"
    c.param_dtype = "float32"
    c.total_steps = 3 if tiny else 4 if quick else 40  # GRPO optimizer steps

    p = c.pipeline
    p.preset = "tiny" if tiny else "standin"  # models/standin.py preset written into WORKDIR/standin
    p.standin_seed = 0  # weight seed of the stand-in
    p.gui.update(scale=GUI_SCALE, resolutions=((1080, 2400),))  # read by the gui_sim source
    p.embodied.update(standin_embodied(*EMBODIED_WH, episodes_per_scene=3))  # read by the embodied_* sources
    n = {"gui_sim": 40, "embodied_objectnav": 14, "embodied_waypoints": 6, "embodied_affordance": 24}
    if quick or tiny:
        n = {"gui_sim": 3, "embodied_objectnav": 1, "embodied_waypoints": 0, "embodied_affordance": 2}
    p.train_sources = n  # episodes per source in the train split
    p.heldout_sources = (
        {"gui_sim": 2, "embodied_objectnav": 1, "embodied_affordance": 1}
        if quick or tiny
        else {"gui_sim": 8, "embodied_objectnav": 3, "embodied_waypoints": 1, "embodied_affordance": 8}
    )
    p.heldout_seed_offset = 1000  # held-out seed = seed + offset: other GUI worlds, other scenes
    p.thought_words = 3  # template thoughts cut to 3 words (0: empty, None: whole): short, learnable on CPU
    p.eval.num_samples = (
        4 if tiny else 8 if quick else None
    )  # held-out samples evaluated (None = all: 82 here)
    p.eval.batch_size = 4 if tiny else 8  # prompts per greedy sampler call
    p.eval.max_new_tokens = 24 if tiny else 48  # greedy response budget (answers are ≈30-40 tokens)
    p.eval.random_init = False  # also evaluate the random stand-in ("init" column)
    # Also answer each held-out sample this many times at the rollout temperature ("sampled/…" metrics):
    # the distribution GRPO optimises, next to the greedy answers the paper reports.
    p.eval.sampled_per_sample = 1 if tiny else 4

    c.data.mix_ratio = "5:5"
    c.data.num_epochs = 3
    # The GUI / navigation templates alone are ≈630 text + ≈140 image tokens (≈770): 896 leaves room for
    # one or two history steps (older ones are dropped, appendix E); affordance prompts (≈320) pad to 384.
    c.data.max_prompt_length = 896
    c.data.prompt_buckets = (384, 896)

    c.rollout.group_size = 5  # G as in the paper
    # 8 prompts per update at lr 2e-5. Measured on one SFT model: single-prompt updates were noisy enough to
    # lower the held-out reward; 4 prompts at lr 1e-5 moved it by less than the noise; 4 prompts at
    # 3e-5 to 1e-4 collapsed or lost grounding; 8 prompts at 2e-5 gave the gain in the docstring.
    c.rollout.prompts_per_rollout = 1 if tiny else 4 if quick else 8  # quick: its few samples
    c.rollout.temperature = 1.0
    c.rollout.max_new_tokens = 16 if tiny else 48  # SFT answers are ≈30-40 tokens

    c.reward.theta_d = THETA_D
    c.objective.beta = 0.0  # no reference forward on CPU; the SFT policy is the only anchor (clip ε = 0.2)

    c.optim.learning_rate = (
        2e-5  # with 8-prompt updates (above); 1e-4 / 2e-5 with 1-prompt updates degraded SFT
    )
    c.optim.schedule = "constant"
    c.optim.weight_decay = 0.0
    c.train.prompts_per_update = c.rollout.prompts_per_rollout
    c.train.micro_batch_size = 5 if tiny else 20  # 4 prompts × G per micro-batch: two per update
    c.train.remat = False  # tiny activations; remat would only cost time

    c.checkpoint.every_steps = None if tiny else 50
    c.log.text_every_steps = None if tiny else 25
    c.log.progress_bar = not tiny

    c.sft.enabled = True  # warm start: answer format + coarse grounding before GRPO
    # SFT trains on the samples GRPO's data schedule selects (data.mix_ratio), so data-ratio ablations
    # change both stages' data.
    c.sft.follow_mix_ratio = True
    c.sft.steps = 4 if tiny else 10 if quick else 250
    c.sft.batch_size = 2 if tiny else 8
    c.sft.learning_rate = 3e-3
    c.sft.warmup_steps = 1 if tiny else 5
    c.sft.max_target_length = 128 if tiny else 80  # 3-word thought + answer + eos is ≤ ≈65 tokens
    c.sft.log_every = 1 if tiny else 25
    # The prompt runs as a stop-gradient prefill and only the ≈40 response slots are trained: ≈2.5× cheaper
    # per step on ≈900-token prompts; measured 300 steps × 8 → held-out format 100 %, reward 0.38.
    c.sft.prompt_gradient = False
    if preset == "base":
        _from_base(c)
    return schema.apply_arg(c, pairs, StandinConfig, knobs=KNOBS, where="configs/standin.py")


# The base preset's task families (`make run`, configs/sweeps.py:base): the base corpus's grounding tasks,
# where the base has a skill for GRPO to sharpen and every family has a held-out grounding success.
BASE_TRAIN = {"gui_grounding": 300, "embodied_affordance": 150, "embodied_objectnav": 15}
BASE_HELDOUT = {"gui_grounding": 200, "embodied_affordance": 200, "embodied_objectnav": 20}
# GRPO steps from the base (4 prompts × G = 5 each, lr 1e-4): chosen on configs/sweeps.py:tune's validation
# set (WORKSPACE "GRPO from the base", third tuning round): +3.7 / +6.5 / +9.0 / +9.3 points at 200 / 400 /
# 800 / 1,600 steps.
BASE_STEPS = 800


def _from_base(c: ml_collections.ConfigDict) -> None:
    """The `base` preset (`make run`): GRPO straight from a pretrained base, as the paper trains Qwen2.5-VL
    without SFT. By default the shipped one (assets/base_standin); another with
    `pipeline.base_model=runs/base/<preset>-<fingerprint>/model` (`make base`).

    The task families are the base corpus's grounding tasks (BASE_TRAIN): GUI element grounding ('Click
    "Wi-Fi".' on unseen phone screens), embodied affordance pointing and ObjectNav steps (moveto and the
    turn / look / stop actions), the same 5:5 GUI:embodied mix and reward as the paper's baseline. The GUI
    simulator's multi-step next-action trajectories (gui_sim) are left out: the base answers them with the
    right action type only 38 % of the time (WORKSPACE "Base pretraining"), so their grounding measures
    action-type recognition more than pointing. The base carries its compact prompt style; answers are an
    empty think block plus the action (≈25 tokens), so prompts fit 384 tokens and responses 32.
    """
    c.pipeline.base_model = SHIPPED_BASE
    c.pipeline.thought_words = 0
    c.pipeline.train_sources = dict(BASE_TRAIN)
    c.pipeline.heldout_sources = dict(BASE_HELDOUT)
    # Most moveto / affordance targets sit at a depth discontinuity (envs/embodied/depth_edges.py), so θh
    # decides something. Measured 2026-12-17 at a fraction of 0.5 (200 steps from the shipped base, θh = 1 m,
    # this VM): the gate blocked 9.2 % of the grounded embodied rollouts (reward/depth_gate_blocked/embodied,
    # mean over steps), under issue 13's 10 %; 0.7 is the fraction used since (WORKSPACE "GRPO from the base").
    c.pipeline.embodied.episode.depth_edge_fraction = 0.7
    c.pipeline.prompt_style = "compact"  # used only without a base (a random stand-in); a base has its own
    c.sft.enabled = False
    c.data.max_prompt_length = 384
    c.data.prompt_buckets = (256, 384)
    c.rollout.max_new_tokens = 32
    c.pipeline.eval.max_new_tokens = 32
    c.pipeline.eval.sampled_per_sample = 1
    c.total_steps = BASE_STEPS
    c.rollout.prompts_per_rollout = c.train.prompts_per_update = 4
    c.optim.learning_rate = 1e-4
    c.log.text_every_steps = None
