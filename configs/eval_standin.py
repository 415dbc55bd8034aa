r"""Evaluation of a policy (or a reference agent) on every suite, at stand-in sizes.

    python experiments/evaluate.py --config=configs/eval_standin.py --policy=runs/standin/export --out=runs/eval
    python experiments/evaluate.py --config=configs/eval_standin.py:quick --policy=oracle --out=/tmp/eval_oracle
    python experiments/evaluate.py --config=configs/eval_standin.py --policy=random --out=runs/eval_random \
        --config.android_control.path=/data/android_control_test.jsonl --config.affordance.where2place=/data/w2p

Expected: `oracle` scores 100 on every GUI SR/GR, affordance SR and ObjectNav SR (VLMnav and Habitat
rules; SPL a little below 100 because Algorithm 1's plan is not the geodesic); `random` and `centre`
score far less. The simulator suites need no data; dataset suites run when their path is set
(otherwise they are listed as skipped). Greedy decoding, as the paper evaluates. `quick` shrinks every
suite to a few samples (a smoke run, a minute or two with a reference agent).

Sizes match configs/standin.py: GUI screenshots at 0.2 × 1080×2400 (216×480), embodied frames 448×252.
Held-out: every simulator world / scene seed is ≥ 2³¹ (navimaster_jax/eval/heldout.py).
"""

import ml_collections

from navimaster_jax.envs.embodied.presets import standin_embodied

SUITES = ("gui_sim,gui_sim_loop,android_control_high,android_control_low,gui_odyssey,affordance_sim,"
          "where2place,robospatial,refspatial,roborefit,objectnav")


def get_config(arg: str = "") -> ml_collections.ConfigDict:
    """Args: "" (full stand-in evaluation) or "quick" (a few samples per suite)."""
    if arg not in ("", "quick"):
        raise ValueError(f"configs/eval_standin.py: unknown arg {arg!r}; use '' or 'quick'")
    quick = arg == "quick"
    c = ml_collections.ConfigDict()
    c.seed = 0  # evaluation seed: shifts the held-out world / scene range and the random agent
    c.suites = SUITES
    c.protocols = "navimaster,os_atlas"  # GUI step-metric protocols (eval/gui.py)

    c.policy = ml_collections.ConfigDict()
    c.policy.batch_size = 4 if quick else 8  # prompts per sampler call (padded: one compile per shape)
    c.policy.max_new_tokens = 96 if quick else 256
    c.policy.greedy = True  # the paper's decoding; False samples with temperature / top_p
    c.policy.temperature = 1.0
    c.policy.top_p = 1.0
    c.policy.dtype = "float32"

    c.gui_sim = ml_collections.ConfigDict()
    c.gui_sim.num_tasks = 3 if quick else 24  # held-out tasks (step-wise and closed loop)
    c.gui_sim.resolution = (1080, 2400)
    c.gui_sim.scale = 0.2
    c.gui_sim.max_steps = 10 if quick else 20  # closed-loop action budget

    c.android_control = ml_collections.ConfigDict()
    c.android_control.path = ""  # a .json/.jsonl export or a directory (data/loaders/android_control.py)
    c.android_control.limit_episodes = 2 if quick else 0  # 0 = all

    c.gui_odyssey = ml_collections.ConfigDict()
    c.gui_odyssey.root = ""  # dataset root with annotations/ and screenshots/
    c.gui_odyssey.split = ""  # e.g. "random:test"; "" = every annotation
    c.gui_odyssey.limit_episodes = 2 if quick else 0

    c.affordance = ml_collections.ConfigDict()
    c.affordance.sim_samples = 3 if quick else 24
    c.affordance.where2place = ""  # dataset roots (eval/affordance.py loaders)
    c.affordance.robospatial = ""
    c.affordance.refspatial = ""
    c.affordance.roborefit = ""
    c.affordance.limit = 5 if quick else 0  # records per dataset, 0 = all

    c.objectnav = ml_collections.ConfigDict()
    c.objectnav.num_episodes = 2 if quick else 12
    c.objectnav.max_steps = 10 if quick else 40  # VLMnav's benchmark budget

    c.embodied = standin_embodied(448, 252, episodes_per_scene=1)  # as configs/standin.py
    c.report = ml_collections.ConfigDict()
    c.report.case_study_per_suite = 2 if quick else 4
    return c
