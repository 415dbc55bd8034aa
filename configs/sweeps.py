r"""The paper's ablations (§4.4, appendices H–I) as sweeps: one `sweep_<name>(add, arg)` per family.

    python experiments/sweep.py --config=configs/sweeps.py --sweep=theta_d --root=runs/sweeps --seeds=3
    python experiments/sweep.py --config=configs/sweeps.py:quick --sweep=reward_mode --root=/tmp/sw --jobs=2
    python experiments/sweep_report.py --root=runs/sweeps          # tables + plots of every sweep there
    python experiments/sweep.py --config=configs/sweeps.py:tiny --sweep=smoke --root=/tmp/sw \
        --set=model_path=/tmp/tiny_model --set=data.dataset_dirs=/tmp/quick_data   # two variants, two steps each

Config args (the base run every variant starts from):
  ""       the stand-in pipeline (configs/standin.py): shared stand-in model, data and SFT warm start per
           seed (ROOT/_prep/), then one GRPO run per variant; eval = configs/eval_standin.py on the
           simulator suites, plus the pipeline's held-out greedy reward. Hours of CPU for a whole family.
  "base"   the issue-13 regime: GRPO from the shipped base (configs/standin.py:base) on its grounding task
           families, one preparation for every seed (pipeline.prep_seed = 0: the same train data and held-out
           set; seeds vary GRPO's data order and sampling), held-out ≥ 1,000 step samples per domain family
           (BASE_HELDOUT), greedy only; the start model is evaluated once per preparation (heldout_before).
  "tune"   the same regime on its own data (pipeline.prep_seed = 1) and a 400 / 400 / 60-episode validation
           set (TUNE_HELDOUT): where the baseline's optimizer settings are chosen (sweep `tuning`), so the
           reported held-out set never steers them.
  "report" the reproduction report's setting (experiments/results/, WORKSPACE.md "Reproduction"): the
           stand-in pipeline with ONE preparation shared by all seeds (pipeline.prep_seed = 0: same data and
           SFT warm start; seeds vary GRPO's data order and sampling), 20 GRPO steps, evaluation on all 82
           held-out samples, greedy plus 1 sampled answer each (no simulator suites: minutes per run).
  "quick"  the same at configs/standin.py:quick sizes with configs/eval_standin.py:quick (numbers mean
           nothing; the plumbing runs in minutes per variant).
  "tiny"   configs/tiny.py (2 steps; give model_path and data.dataset_dirs with --set); tiny eval.
  "paper"  configs/navimaster_7b.py (give model_path / dataset_dirs); eval on the paper's analysis
           benchmarks AC-High/Low, Where2Place, RefSpatial (give their paths with --eval_set).

Expected: one ROOT/<sweep>/<variant>/seed_<k>/ per run with the trainer's workdir, eval/ and results.json
(written last); a rerun prints "finished earlier, skipped" for each; `:tiny` smoke ≈ 2.5 min for both runs (2026-12-16, 2 cores).
The paper's own findings (θd = 200 best, θh = 0.1 m hurts, dense > sparse, absolute > relative, 5:5 and
mix best) are for the 7B model; on the random-init stand-in the sweeps check the mechanism, not those
numbers. Seeds: seed_k runs the whole pipeline (data, SFT, GRPO, eval sampling) with config.seed + k.

θd on small images. The paper's θd values (100–400 px) are defined on frames ≥ 1280×720; the stand-in
frames have a ≈520 px diagonal and use θd = 70 px for the paper's 200 (configs/standin.py). Every pixel
threshold of a sweep is mapped with the SAME RATIO to the default: θ = paper_px × (base θd / 200), so on
the stand-in 100/200/300/400 px → 35/70/105/140 px and the sparse θ̂d = 20 px → 7 px; with "paper" the
ratio is 1. θh is in metres and the relative threshold (140 on 0–1000 coordinates) is size-free: both are
used as in the paper. A sweep's variant names keep the paper's values (theta_d_100 is θd = 35 px here).
"""

import importlib.util
import os

import ml_collections

from navimaster_jax import schema
from navimaster_jax.train.config import TrainConfig
from navimaster_jax.workflows.config import StandinConfig

REPORT_STEPS = 20  # GRPO steps per run of the "report" setting (4 prompts × G = 5 each)
PAPER_THETA_D = 200.0  # the paper's default θd, pixels of ≥1280×720 frames
ARGS = ("", "base", "tune", "report", "quick", "tiny", "paper")
# The base setting's held-out set (issue 13 §3: ≥ 1,000 step samples per domain family, from held-out seeds):
# 1,000 GUI grounding and 1,000 affordance episodes of one step each, 150 ObjectNav episodes (≈ 7 steps each).
BASE_HELDOUT = {"gui_grounding": 1000, "embodied_affordance": 1000, "embodied_objectnav": 150}
# GRPO steps of the "base" / "tune" baseline (4 prompts × G = 5, lr 1e-4, constant): configs/standin.py
# BASE_STEPS, chosen on the "tune" setting's validation set before the 800-step seed study ran.
# The "tune" setting's validation set: other data (prep_seed 1), so tuning never sees BASE_HELDOUT.
TUNE_HELDOUT = {"gui_grounding": 400, "embodied_affordance": 400, "embodied_objectnav": 60}
_HERE = os.path.dirname(os.path.abspath(__file__))


def _load(name: str):
    # Sibling configs by path: config files are loaded by path, so `configs` need not be importable.
    spec = importlib.util.spec_from_file_location(f"_sweeps_{name}", os.path.join(_HERE, f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _split(arg: str) -> tuple[str, dict[str, str]]:
    return schema.split_arg(arg, ARGS, "configs/sweeps.py")


def get_config(arg: str = "") -> ml_collections.ConfigDict:
    """The base run config of every variant: a preset (module docstring), then typed key=value pairs for
    the base config (e.g. "quick,seed=3")."""
    preset, pairs = _split(arg)
    c = _base(preset)
    return schema.apply_arg(
        c, pairs, StandinConfig if "pipeline" in c else TrainConfig, where="configs/sweeps.py"
    )


def _base(arg: str) -> ml_collections.ConfigDict:
    if arg in ("", "quick"):
        return _load("standin").get_config(arg)
    if arg in ("base", "tune"):
        c = _load("standin").get_config("base")  # GRPO from the shipped base (configs/standin.py:base)
        # one data set and one held-out set for every seed and variant; "tune" draws its own (prep_seed 1)
        c.pipeline.prep_seed = 1 if arg == "tune" else 0
        c.pipeline.train_sources = {
            "gui_grounding": 600,
            "embodied_affordance": 300,
            "embodied_objectnav": 30,
        }
        c.pipeline.heldout_sources = dict(TUNE_HELDOUT if arg == "tune" else BASE_HELDOUT)
        c.pipeline.eval.sampled_per_sample = 0  # greedy only: the paper's protocol, and half the time
        c.checkpoint.every_steps = 50  # an interrupted run resumes from its last 50-step checkpoint
        return c
    if arg == "report":
        c = _load("standin").get_config("")
        c.pipeline.prep_seed = 0  # one data set and SFT warm start for every seed
        # The GRPO settings the committed report (experiments/results/) ran with: 4 prompts per update at
        # lr 1e-5 (configs/standin.py has since moved to 8 prompts at 2e-5).
        c.rollout.prompts_per_rollout = c.train.prompts_per_update = 4
        c.train.micro_batch_size = 20
        c.optim.learning_rate = 1e-5
        c.total_steps = REPORT_STEPS
        c.pipeline.eval.sampled_per_sample = 1
        c.checkpoint.every_steps = 10  # an interrupted run resumes from its last 10-step checkpoint
        c.log.text_every_steps = None
        return c
    if arg == "tiny":
        c = _load("tiny").get_config("nokl")
        c.checkpoint.every_steps = None  # end only: a 2-step run needs no intermediate checkpoint
        c.log.text_every_steps = None
        return c
    return _load("navimaster_7b").get_config("")


def get_eval_config(arg: str = "") -> ml_collections.ConfigDict | None:
    """The evaluator's config for each run's export (None: only the pipeline's held-out evaluation)."""
    arg, _ = _split(arg)
    if arg in ("base", "tune", "report"):
        return None
    ev = _load("eval_standin")
    if arg == "":
        c = ev.get_config("")
        c.suites = "gui_sim,gui_sim_loop,affordance_sim,objectnav"  # the suites that need no dataset
        return c
    if arg == "quick":
        c = ev.get_config("quick")
        c.suites = "gui_sim,affordance_sim,objectnav"
        return c
    if arg == "tiny":
        c = ev.get_config("quick")
        c.suites = "gui_sim,affordance_sim"
        c.gui_sim.num_tasks = 1
        c.affordance.sim_samples = 1
        c.policy.batch_size = 1
        c.policy.max_new_tokens = 4
        c.report.case_study_per_suite = 1
        return c
    c = ev.get_config("")
    c.suites = "android_control_high,android_control_low,where2place,refspatial"  # paper §4.4
    c.policy.dtype = "bfloat16"
    c.policy.max_new_tokens = 1024
    return c


def eval_online(arg: str = "") -> ml_collections.ConfigDict | None:
    """The `online` family's evaluator (issue #16: closed-loop GUI task success and ObjectNav SR / SPL on
    held-out seeds), for every variant, the offline one included; the stand-in's held-out step evaluation
    runs as well. Sizes from issue #13 §3's rule (a standard error of at most 3 points per run):
    sqrt(p(1 − p)/n) ≤ 0.03 holds for SR ≤ 20 % at 180 GUI tasks (within 20 actions) and SR ≤ 30 % at 240
    ObjectNav episodes (VLMnav's 40 steps); the shipped base scores 0 % and ≈ 12 % there. `tiny`: a smoke
    size; `paper`: the 7B's dataset suites (get_eval_config)."""
    preset, _ = _split(arg)
    if preset == "paper":
        return get_eval_config(arg)
    small = preset in ("quick", "tiny")
    c = _load("eval_standin").get_config("quick" if small else "")
    c.suites = "gui_sim_loop,objectnav"
    if preset == "tiny":
        c.gui_sim.num_tasks, c.gui_sim.max_steps = 1, 2
        c.objectnav.num_episodes, c.objectnav.max_steps = 1, 2
        c.policy.batch_size, c.policy.max_new_tokens = 1, 4
        c.report.case_study_per_suite = 1
    elif not small:
        c.gui_sim.num_tasks, c.gui_sim.max_steps = 180, 20
        c.objectnav.num_episodes, c.objectnav.max_steps = 240, 40
    return c


def theta_scale(arg: str = "") -> float:
    """Base θd / the paper's 200 px: the factor mapping the paper's pixel thresholds to the base config."""
    return float(get_config(arg).reward.theta_d) / PAPER_THETA_D


def _px(value: float, arg: str) -> float:
    return round(value * theta_scale(arg), 3)


# ---- the sweeps -----------------------------------------------------------------------------------------


def sweep_baseline(add, arg=""):
    """The baseline alone (θd = 200 px scaled, θh = 1 m, λ = (0.1, 1, 1), dense, absolute, 5:5): its seeds
    measure GRPO's held-out grounding gain over the model it starts from (summary.json
    baseline_grounding_gain) and the seed spread the other families' power rests on."""
    add(name="baseline")


def sweep_tuning(add, arg=""):
    """The baseline's optimizer settings, tuned on the "tune" setting (its own train data and validation set,
    never the reported held-out set) before the reward-design families run: the learning rate at the
    same rollout budget per run (200 steps × 4 prompts × G = 5). `tuning_steps`: the number of steps."""
    for lr in (1e-4, 3e-4, 1e-3):
        add(name=f"lr_{lr:g}", **{"optim.learning_rate": lr, "total_steps": 200})


def sweep_tuning_steps(add, arg=""):
    """Longer runs at the baseline's rate on the "tune" setting: does the held-out gain keep growing with steps
    (the constant schedule makes a longer run's first 200 steps those of the 200-step run)?"""
    for steps in (400, 800):
        add(name=f"steps_{steps}", **{"total_steps": steps})


def sweep_tuning_long(add, arg=""):
    """The third tuning round on the "tune" setting: 1,600 steps at the baseline's rate (does the gain keep
    growing past 800?), and 800 steps with DAPO's dynamic sampling (zero-variance groups dropped and
    refilled: does GRPO's shrinking signal, 21 % → 39 % equal-reward groups over 800 steps, cap the gain?)."""
    add(name="steps_1600", **{"total_steps": 1600})
    add(name="dynamic_800", **{"total_steps": 800, "rollout.dynamic_sampling.enabled": True})


def sweep_dynamic_sampling(add, arg=""):
    """Issue #15: DAPO's dynamic sampling (rollout.dynamic_sampling: groups whose G rewards are all equal are
    dropped and refilled from the schedule, up to 4 rounds) against plain GRPO, at the same number of
    optimizer steps (so dynamic sampling spends ≈ 2× the rollouts: it pays its sampling, not its updates)."""
    add(name="grpo")
    add(name="dynamic", **{"rollout.dynamic_sampling.enabled": True})


def _online_overrides(mode: str, steps: int) -> dict:
    """configs/online_standin.py's online block (G = 5 episodes, T = 10 turns, 4 groups per step, half GUI,
    at the base's frames) as dotted overrides, with advantage.mode = `mode`, for `steps` optimizer steps."""
    out: dict = {}

    def flat(prefix: str, block) -> None:
        for key, value in block.items():
            if isinstance(value, dict):
                flat(f"{prefix}.{key}", value)
            else:
                out[f"{prefix}.{key}"] = value

    flat("online", _load("online_standin").get_config("").online.to_dict())
    out.update({"online.advantage.mode": mode, "online.filmstrip_every_steps": None, "total_steps": steps})
    return out


# Turn rows an online step of configs/online_standin.py trains on (4 groups × G = 5 episodes × the mean
# episode length), measured from the shipped base: 163 on average over the first 6 steps of the default run
# (153-170; every GUI episode ran to T = 10, ObjectNav 5.3-7.0 turns; 2026-12-24). The `online` family gives
# its online variants the offline baseline's budget of sampled responses (steps × 20 rows): 100 steps.
ONLINE_ROWS_PER_STEP = 160


def sweep_online(add, arg=""):
    """Issue #16: offline GRPO (the paper: one step of an expert trajectory per sample) against online
    multi-turn GRPO in the simulators with the step reward, the episode reward only, and GiGPO, from the same
    base, at the same budget of sampled responses (offline 4 prompts × G = 5 per step; online every turn
    taken is one response). Judged on the same held-out step samples as every family and, closed loop
    (`eval_online`, every variant), on GUI task success and ObjectNav SR / SPL in held-out worlds."""
    steps = max(1, round(_load("standin").BASE_STEPS * 20 / ONLINE_ROWS_PER_STEP))
    add(name="offline")
    add(name="online_step", **_online_overrides("step", steps))
    add(name="online_episode", **_online_overrides("episode", steps))
    add(name="online_gigpo", **_online_overrides("gigpo", steps))


def sweep_smoke(add, arg=""):
    """Two θd variants: the end-to-end check of the machinery (tests, `:tiny`)."""
    for px in (100, 200):
        add(name=f"theta_d_{px}", **{"reward.theta_d": _px(px, arg)})


def sweep_theta_d(add, arg=""):
    """Table 11: θd ∈ {100, 200, 300, 400} px (scaled to the base frames)."""
    for px in (100, 200, 300, 400):
        add(name=f"theta_d_{px}", **{"reward.theta_d": _px(px, arg)})


def sweep_theta_h(add, arg=""):
    """Table 12: θh off, 0.1, 1, 10 m (off = θh None: the depth gate switched off)."""
    add(name="theta_h_off", **{"reward.theta_h": None})
    for m in (0.1, 1.0, 10.0):
        add(name=f"theta_h_{m:g}", **{"reward.theta_h": m})


def sweep_lambdas(add, arg=""):
    """Table 8 (hyperparameters): (λ1, λ2, λ3) ∈ {(0.1,1,1), (1,1,1), (0.1,1,2), (0.1,2,1)}."""
    for lam in ((0.1, 1.0, 1.0), (1.0, 1.0, 1.0), (0.1, 1.0, 2.0), (0.1, 2.0, 1.0)):
        add(name="lambda_" + "_".join(f"{x:g}" for x in lam), **{"reward.lambdas": lam})


def sweep_reward_mode(add, arg=""):
    """Fig. 4(c, d): dense (θd) vs sparse (θ̂d = 20 px, scaled) vs stepped (the public code's steps)."""
    add(name="dense", **{"reward.variant": "dense"})
    add(name="sparse", **{"reward.variant": "sparse", "reward.sparse_radius": _px(20.0, arg)})
    add(name="stepped", **{"reward.variant": "stepped"})


def sweep_threshold(add, arg=""):
    """Table 10: absolute θd vs a relative threshold (140 on 0–1000 normalised coordinates)."""
    add(name="absolute", **{"reward.variant": "dense"})
    add(name="relative", **{"reward.variant": "relative", "reward.relative_threshold": 140.0})


def sweep_reward_zoo(add, arg=""):
    """Issue #15: NaviMaster's dense R_G vs the GUI-grounding literature's point rewards (rewards/variants.py):
    gaussian (GUI-G²), quadratic (SE-GUI), chebyshev (UI-AGILE), hit (GTA1). GUI steps with an element box
    use it. Steps without one (embodied moveto) use each variant's fallback, which is tied to the base θd (or
    to the sparse θ̂d for hit, scaled like reward_mode's). quadratic and chebyshev reach R_G = 2, as
    published, so their training reward is on a larger scale. The held-out set is judged by the base dense
    reward for every variant. `release` is the public NaviMaster code's reward on the response text
    (rewards/release.py): its 20 px × 10 staircase is NOT scaled to the frames (the public code has absolute
    pixels; on the stand-in frames it reaches 200 px, ≈ 3× the scaled θd), with no depth gate and the public
    format checks; `stepped` in reward_mode is the scaled counterpart on the kernel."""
    add(name="dense", **{"reward.variant": "dense"})
    for variant in ("gaussian", "quadratic", "chebyshev"):
        add(name=variant, **{"reward.variant": variant})
    add(name="hit", **{"reward.variant": "hit", "reward.sparse_radius": _px(20.0, arg)})
    add(
        name="release",
        **{"reward.variant": "release", "reward.theta_h": None, "reward.theta_d": PAPER_THETA_D},
    )


def sweep_paper_vs_release(add, arg=""):
    """Issue #15: the paper's reward (dense R_G with the depth gate, θd scaled to the frames) against the one
    the public NaviMaster code trains with (`release`: the 20 px × 10 staircase in absolute pixels, no depth
    gate, its own text parse and format checks, look_down grounding 0, input_text type 0.5 on a wrong text).
    The two variants of reward_zoo that matter most to a NaviMaster user, as a family of their own so they can
    be run at more seeds than the whole zoo; the held-out set is judged by the base dense reward for both."""
    add(name="dense", **{"reward.variant": "dense"})
    add(
        name="release",
        **{"reward.variant": "release", "reward.theta_h": None, "reward.theta_d": PAPER_THETA_D},
    )


# The objective family's rollout size: 4 optimizer steps per rollout (the public code's 512 / 128), so
# three of every four updates are off-policy and the ratio clips can act.
OBJECTIVE_UPDATES_PER_ROLLOUT = 4


def sweep_objective(add, arg=""):
    """Issue #15: the GRPO-family objectives, one config field apart (objective.LOSS_TYPES): grpo (the
    paper), dr_grpo (R − mean R, constant normaliser), dapo (clip-higher 0.28, token-level, no KL), gspo
    (sequence ratio, ε 3e-4 / 4e-4), cispo (clipped, stopped IS weight on a REINFORCE token loss).

    Not in the base regime as it stands: there one rollout feeds one optimizer step, so π_old = π_θ and the
    ratio is 1 up to the sampler's rounding; every loss type's gradient is then the plain policy gradient
    (tests/test_objective_variants.py, on-policy), so dapo and cispo would repeat grpo's runs and gspo
    would differ only in weighting sequences by 1/|y_i|. Every variant, grpo included, samples
    OBJECTIVE_UPDATES_PER_ROLLOUT × the update's prompts per rollout (π_old recomputed by the scorer), the
    same optimizer steps, prompts per update and data, so the clips see off-policy ratios as in the public
    code; this family's grpo is therefore its own baseline, not a twin of the base runs."""
    rollout = int(get_config(arg).train.prompts_per_update) * OBJECTIVE_UPDATES_PER_ROLLOUT
    for loss_type in ("grpo", "dr_grpo", "dapo", "gspo", "cispo"):
        add(name=loss_type, **{"objective.loss_type": loss_type, "rollout.prompts_per_rollout": rollout})


def sweep_lora_vs_full(add, arg=""):
    """Issue #15: LoRA (optim.trainable = "lora": rank 16, α 32, no dropout, the text decoder's seven
    projections) against full fine-tuning at the stand-in scale, the same steps and data. LoRA runs at the
    baseline's learning rate and at 10× it (LoRA's usual larger rate; fixed here before any run, not tuned).
    On the 128-wide stand-in, rank 16 is 1/8 of the width: far less of a restriction than on 7B (3,584)."""
    add(name="full")
    add(name="lora", **{"optim.trainable": "lora"})
    lr = float(get_config(arg).optim.learning_rate) * 10
    add(name="lora_lr10x", **{"optim.trainable": "lora", "optim.learning_rate": lr})


def sweep_data_ratio(add, arg=""):
    """Fig. 5(a): GUI:embodied ∈ {0:10, 1:9, 3:7, 5:5}."""
    for gui, emb in ((0, 10), (1, 9), (3, 7), (5, 5)):
        add(name=f"ratio_{gui}_{emb}", **{"data.mix_ratio": f"{gui}:{emb}"})


def sweep_data_usage(add, arg=""):
    """Fig. 7 / Table 8: one mixed stage vs GUI → embodied vs embodied → GUI."""
    add(name="mix", **{"data.stages": "mix"})
    add(name="gui_then_embodied", **{"data.stages": "gui_then_embodied"})
    add(name="embodied_then_gui", **{"data.stages": "embodied_then_gui"})


def sweep_domains(add, arg=""):
    """Table 8: mixed data vs without GUI vs without embodied data."""
    add(name="mixed", **{"data.mix_ratio": "5:5"})
    add(name="wo_gui", **{"data.mix_ratio": "0:10"})
    add(name="wo_embodied", **{"data.mix_ratio": "10:0"})


def sweep_reward_components(add, arg=""):
    """Table 9: the full reward vs without the format (λ1 = 0) or type (λ2 = 0) reward."""
    add(name="full", **{"reward.lambdas": (0.1, 1.0, 1.0)})
    add(name="wo_format", **{"reward.lambdas": (0.0, 1.0, 1.0)})
    add(name="wo_type", **{"reward.lambdas": (0.1, 0.0, 1.0)})
