"""Sweeps: definitions → overrides, a two-variant sweep end to end on the tiny preset (train, eval, skip on
rerun, resume of an unfinished run, report tables and PNGs), clear errors before any run, subprocess jobs.

One in-process sweep (two variants × two GRPO steps, tiny eval) is shared by the end-to-end tests; a
persistent compilation cache (the session's, tests/conftest.py) lets the second variant reuse the first's compilations.
"""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys

import ml_collections
import pytest
from toy import TOY_PARSER, write_toy_dataset

from navimaster_jax.models.standin import write_standin
from navimaster_jax.train.config import TrainConfig
from navimaster_jax.train.logger import read_metrics
from navimaster_jax.workflows.kinds import GRPO, STANDIN, workflow_for
from navimaster_jax.workflows.sweeps import (
    SweepError,
    SweepRunError,
    aggregate,
    apply_overrides,
    build_report,
    expand,
    flatten_results,
    load_module,
    parse_assignment,
    plan,
    run_sweep,
)
from navimaster_jax.workflows.sweeps import report as report_mod
from navimaster_jax.workflows.sweeps import runner as runner_mod
from navimaster_jax.workflows.sweeps.runs import read_results, write_json
from navimaster_jax.workflows.sweeps.spec import split_config_arg

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SWEEPS = os.path.join(ROOT, "configs", "sweeps.py")
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
EVAL_SET = {"suites": "affordance_sim"}
# In-process runs use the toy parser (tests/toy.py, registered by the import above) so that rewards vary
# within a group; subprocess runs do not have it and keep the real "answer" parser.
TOY_SET = {"rollout.parser": TOY_PARSER}


@pytest.fixture(scope="module")
def assets(tmp_path_factory):
    root = tmp_path_factory.mktemp("sweep_assets")
    model = write_standin(str(root / "model"), preset="tiny", seed=0)
    data = write_toy_dataset(str(root / "data"), n_embodied=4, n_gui=2)
    return {"model_path": model, "data.dataset_dirs": data}


@pytest.fixture(scope="module")
def toy_set(assets):
    """The --set of the in-process tiny sweeps: the assets and the toy parser."""
    return {**assets, **TOY_SET}


@pytest.fixture(scope="module")
def tiny_sweep(toy_set, tmp_path_factory):
    root = str(tmp_path_factory.mktemp("sweep_root"))
    # One eval suite (one image shape to compile) keeps the module inside its time budget.
    runs = plan(f"{SWEEPS}:tiny", "smoke", root, set_overrides=toy_set, eval_set=EVAL_SET)
    out = run_sweep(runs, jobs=1)
    return root, runs, out


# ---- definitions and overrides --------------------------------------------------------------------------


def test_sweep_definitions_expand_to_paper_values_scaled():
    module = load_module(SWEEPS)
    # Stand-in: the paper's pixel thresholds at the stand-in's ratio 70 / 200.
    got = {v.name: dict(v.overrides) for v in expand(module, "theta_d", "")}
    assert got == {f"theta_d_{px}": {"reward.theta_d": px * 0.35} for px in (100, 200, 300, 400)}
    assert [dict(v.overrides) for v in expand(module, "theta_d", "paper")] == [
        {"reward.theta_d": float(px)} for px in (100, 200, 300, 400)
    ]
    sparse = {v.name: dict(v.overrides) for v in expand(module, "reward_mode", "")}["sparse"]
    assert sparse == {"reward.variant": "sparse", "reward.sparse_radius": 7.0}
    assert [dict(v.overrides) for v in expand(module, "theta_h")] == [
        {"reward.theta_h": None},
        {"reward.theta_h": 0.1},
        {"reward.theta_h": 1.0},
        {"reward.theta_h": 10.0},
    ]
    assert [v.overrides["data.mix_ratio"] for v in expand(module, "data_ratio")] == [
        "0:10",
        "1:9",
        "3:7",
        "5:5",
    ]
    assert [v.overrides["reward.lambdas"] for v in expand(module, "reward_components")] == [
        (0.1, 1.0, 1.0),
        (0.0, 1.0, 1.0),
        (0.1, 0.0, 1.0),
    ]
    assert {v.name: v.overrides["data.stages"] for v in expand(module, "data_usage")} == {
        "mix": "mix",
        "gui_then_embodied": "gui_then_embodied",
        "embodied_then_gui": "embodied_then_gui",
    }


def test_the_objective_family_runs_off_policy_in_the_base_regime(tmp_path):
    """On-policy (one update per rollout, the base regime) every loss type's gradient is grpo's: the family
    samples 4 updates' prompts per rollout for every variant, so π_old is recomputed and the clips can act."""
    from navimaster_jax.train.config import validate

    runs = plan(f"{SWEEPS}:base", "objective", str(tmp_path), seeds=1)
    assert [r.variant for r in runs] == ["grpo", "dr_grpo", "dapo", "gspo", "cispo"]
    for r in runs:
        cfg = runner_mod.build_config(r).copy_and_resolve_references()
        for block in ("pipeline", "sft"):  # the stand-in pipeline's blocks, not the trainer's
            del cfg[block]
        t = validate(cfg)
        assert (t.updates_per_rollout, t.recompute_old_logprobs, t.train.prompts_per_update) == (4, True, 4)
        assert t.objective.loss_type == r.variant


@pytest.mark.parametrize(
    "sweep",
    [
        "theta_d",
        "theta_h",
        "lambdas",
        "reward_mode",
        "threshold",
        "data_ratio",
        "data_usage",
        "domains",
        "reward_components",
        "reward_zoo",
        "objective",
        "dynamic_sampling",
        "lora_vs_full",
        "paper_vs_release",
    ],
)
def test_every_shipped_sweep_validates_on_the_standin(sweep, tmp_path):
    runs = plan(SWEEPS, sweep, str(tmp_path), seeds=2)
    assert len({r.workdir for r in runs}) == len(runs) and {r.seed for r in runs} == {0, 1}
    for r in runs:  # each variant's built config carries exactly its overrides
        cfg = runner_mod.build_config(r)
        for key, value in r.overrides.items():
            node = cfg
            for part in key.split("."):
                node = node[part]
            assert node == value, (r.variant, key)
        assert cfg.seed == r.seed  # base seed 0 + k
    assert not os.listdir(tmp_path)  # planning runs nothing


def test_apply_overrides_copies_and_refuses_unknown_fields():
    base = ml_collections.ConfigDict({"reward": {"theta_d": 200.0, "lambdas": (0.1, 1.0, 1.0)}, "seed": 0})
    out = apply_overrides(base, {"reward.theta_d": 70.0, "reward.lambdas": [0.0, 1.0, 1.0]})
    assert out.reward.theta_d == 70.0 and out.reward.lambdas == (0.0, 1.0, 1.0)
    assert base.reward.theta_d == 200.0  # the input is untouched
    with pytest.raises(SweepError, match=r"variant 'v': unknown config field 'reward.theta_dd'.*theta_d"):
        apply_overrides(base, {"reward.theta_dd": 1.0}, where="variant 'v'")
    with pytest.raises(SweepError, match=r"unknown config field 'rewards.theta_d' \(no block 'rewards'"):
        apply_overrides(base, {"rewards.theta_d": 1.0})
    with pytest.raises(SweepError, match=r"config field 'reward\.theta_d'"):
        apply_overrides(base, {"reward.theta_d": "far"})  # ConfigDict keeps field types


def test_expand_rejects_bad_definitions(tmp_path):
    path = tmp_path / "defs.py"
    path.write_text(
        "def get_config(arg=''):\n    return None\n"
        "def sweep_dup(add):\n    add(name='a', x=1)\n    add(name='a', x=2)\n"
        "def sweep_slash(add):\n    add(name='a/b', x=1)\n"
        "def sweep_empty(add):\n    pass\n"
        "def sweep_key(add):\n    add(name='a', **{'x..y': 1})\n"
    )
    module = load_module(str(path))
    for sweep, msg in (
        ("dup", "duplicate variant name 'a'"),
        ("slash", "directory-safe"),
        ("empty", "added no variant"),
        ("key", "not a dotted field name"),
        ("nope", r"no sweep_nope\(add\).*'dup', 'empty', 'key', 'slash'"),
    ):
        with pytest.raises(SweepError, match=msg):
            expand(module, sweep)
    with pytest.raises(SweepError, match="config file not found"):
        load_module(str(tmp_path / "missing.py"))


def test_cli_helpers():
    assert parse_assignment("reward.theta_d=100") == ("reward.theta_d", 100)
    assert parse_assignment("reward.lambdas=(0, 1, 1)") == ("reward.lambdas", (0, 1, 1))
    assert parse_assignment("model_path=/tmp/m") == ("model_path", "/tmp/m")
    with pytest.raises(SweepError, match="FIELD=VALUE"):
        parse_assignment("model_path")
    assert split_config_arg("configs/sweeps.py:tiny") == ("configs/sweeps.py", "tiny")
    assert split_config_arg("configs/sweeps.py") == ("configs/sweeps.py", "")


@pytest.mark.e2e
def test_unknown_field_fails_before_any_run(tmp_path, monkeypatch):
    path = tmp_path / "bad.py"
    path.write_text(
        f"import importlib.util\n"
        f"spec = importlib.util.spec_from_file_location('tiny', {os.path.join(ROOT, 'configs', 'tiny.py')!r})\n"
        f"tiny = importlib.util.module_from_spec(spec)\nspec.loader.exec_module(tiny)\n"
        f"def get_config(arg=''):\n    return tiny.get_config()\n"
        f"def sweep_bad(add):\n    add(name='ok', **{{'reward.theta_d': 100.0}})\n"
        f"    add(name='typo', **{{'reward.theta_dd': 100.0}})\n"
        f"def sweep_badvalue(add):\n    add(name='zero_h', **{{'reward.theta_h': 0.0}})\n"
    )
    called = []
    monkeypatch.setattr("navimaster_jax.train.loop.train_and_evaluate", lambda *a: called.append(a))
    root = tmp_path / "root"
    with pytest.raises(
        SweepError, match=r"sweep 'bad', variant 'typo': unknown config field 'reward.theta_dd'"
    ):
        plan(str(path), "bad", str(root))
    with pytest.raises(
        SweepError,
        match=r"variant 'zero_h': config\.reward\.theta_h must be None \(gate off\) "
        r"or a finite number > 0, got 0\.0",
    ):
        plan(str(path), "badvalue", str(root))
    assert not called and not root.exists()
    # The CLI: one line naming the field, non-zero exit, nothing created.
    proc = subprocess.run(
        [
            sys.executable,
            os.path.join(ROOT, "experiments", "sweep.py"),
            f"--config={path}",
            "--sweep=bad",
            f"--root={root}",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode != 0
    assert "error: sweep 'bad', variant 'typo': unknown config field 'reward.theta_dd'" in proc.stderr
    assert not root.exists()


# ---- report pieces ---------------------------------------------------------------------------------------


def test_flatten_and_aggregate_by_hand():
    res = {
        "train": {"reward/total": 0.5, "step": 2, "logged_steps": 2},
        "eval": {
            "agent": "x",
            "suites": ["gui_sim"],
            "timing_s": {"gui_sim": 1.0},
            "gui_sim": {
                "n": 8,
                "navimaster": {"SR": 25.0, "GR": None, "n": 8, "alignment": {"missing": 0}},
                "ok": True,
            },
        },
        "heldout": {"mean_reward": 0.25, "seconds": 3.0},
    }
    assert flatten_results(res) == {
        "train/reward/total": 0.5,
        "train/step": 2.0,
        "eval/gui_sim/navimaster/SR": 25.0,
        "heldout/mean_reward": 0.25,
    }
    rows = [
        {"variant": "a", "metrics": {"m": 1.0}},
        {"variant": "a", "metrics": {"m": 3.0}},
        {"variant": "b", "metrics": {"m": 2.0}},
    ]
    variants, metrics, table = aggregate(rows)
    assert variants == ["a", "b"] and metrics == ["m"]
    assert table["a"]["m"] == {"mean": 2.0, "std": pytest.approx(2**0.5), "min": 1.0, "max": 3.0, "n": 2}
    assert table["b"]["m"]["std"] == 0.0 and table["b"]["m"]["n"] == 1


def test_plot_axis_of_sweeps():
    ratio = {f"r{g}": {"data.mix_ratio": f"{g}:{10 - g}"} for g in (0, 1, 3, 5)}
    assert report_mod.axis_of(ratio, list(ratio)) == ("data.mix_ratio", [0.0, 0.1, 0.3, 0.5])
    theta = {"a": {"reward.theta_d": 35.0}, "b": {"reward.theta_d": 70.0}}
    assert report_mod.axis_of(theta, ["a", "b"]) == ("reward.theta_d", [35.0, 70.0])
    gate = {"off": {"reward.theta_h": None}, "on": {"reward.theta_h": 1.0}}
    assert report_mod.axis_of(gate, ["off", "on"]) is None  # "off" is no point on a metre axis
    modes = {"dense": {"reward.variant": "dense"}, "sparse": {"reward.variant": "sparse"}}
    assert report_mod.axis_of(modes, ["dense", "sparse"]) is None


# ---- end to end on the tiny preset ----------------------------------------------------------------------


@pytest.mark.e2e
def test_tiny_sweep_end_to_end(tiny_sweep):
    root, runs, out = tiny_sweep
    assert out == {"skipped": [], "ran": ["theta_d_100/seed_0", "theta_d_200/seed_0"]}
    for run, theta in zip(runs, (100.0, 200.0)):  # configs/tiny.py keeps θd = 200: scale 1
        assert run.workdir == os.path.join(root, "smoke", run.variant, "seed_0")
        cfg = json.load(open(os.path.join(run.workdir, "config.json")))
        assert cfg["reward"]["theta_d"] == theta and cfg["model_path"] == runs[0].set_overrides["model_path"]
        assert cfg["rollout"]["parser"] == TOY_PARSER
        res = json.load(open(os.path.join(run.workdir, "results.json")))
        assert res["overrides"] == {"reward.theta_d": theta} and res["variant"] == run.variant
        assert [r["step"] for r in read_metrics(run.workdir)] == [1, 2] and res["train"]["step"] == 2
        assert res["eval"]["suites"] == ["affordance_sim"] and "SR" in res["eval"]["affordance_sim"]
        assert os.path.isfile(os.path.join(run.workdir, "eval", "results.json"))
        assert os.path.isfile(os.path.join(run.workdir, "export", "config.json"))
    meta = json.load(open(os.path.join(root, "smoke", "sweep.json")))
    assert [v["name"] for v in meta["variants"]] == ["theta_d_100", "theta_d_200"]
    assert not os.path.exists(os.path.join(root, "_prep"))  # a plain GRPO config prepares nothing


@pytest.mark.e2e
def test_rerun_skips_finished_and_resumes_unfinished(tiny_sweep, toy_set, monkeypatch):
    root, runs, _ = tiny_sweep
    calls = []
    real = runner_mod.run_one

    def counting(run, log=print):
        calls.append(run.variant)
        return real(run, log)

    monkeypatch.setattr(runner_mod, "run_one", counting)
    again = plan(f"{SWEEPS}:tiny", "smoke", root, set_overrides=toy_set, eval_set=EVAL_SET)
    assert run_sweep(again, jobs=1) == {"skipped": ["theta_d_100/seed_0", "theta_d_200/seed_0"], "ran": []}
    assert calls == []
    # An unfinished run (no results.json: killed during eval) runs again; the trainer resumes from its
    # final checkpoint, so no step is redone and metrics.jsonl keeps one line per step.
    target = runs[1].workdir
    before = read_metrics(target)
    os.remove(os.path.join(target, "results.json"))
    finished = []
    out = run_sweep(again, jobs=1, on_done=lambda r: finished.append(r.variant))
    assert out == {"skipped": ["theta_d_100/seed_0"], "ran": ["theta_d_200/seed_0"]}
    assert calls == ["theta_d_200"] and finished == ["theta_d_200"]  # on_done: only the runs finished here
    # Rows equal to the timing fields: no step was trained again (a redone step has other timings).
    assert read_metrics(target) == before and [r["step"] for r in before] == [1, 2]
    assert json.load(open(os.path.join(target, "results.json")))["train"]["step"] == 2
    # A changed definition must not reuse the finished run of the old one.
    with open(os.path.join(target, "results.json")) as f:
        res = json.load(f)
    res["overrides"] = {"reward.theta_d": 123.0}
    with open(os.path.join(target, "results.json"), "w") as f:
        json.dump(res, f)
    with pytest.raises(SweepError, match="holds a finished run with overrides"):
        plan(f"{SWEEPS}:tiny", "smoke", root, set_overrides=toy_set)
    res["overrides"] = {"reward.theta_d": 200.0}
    with open(os.path.join(target, "results.json"), "w") as f:
        json.dump(res, f)


@pytest.mark.e2e
def test_report_lists_both_variants(tiny_sweep, tmp_path):
    root, _, _ = tiny_sweep
    out = build_report(root, str(tmp_path / "report"))
    s = out["sweeps"]["smoke"]
    assert s["variants"] == ["theta_d_100", "theta_d_200"]
    with open(s["csv"]) as f:
        rows = list(csv.DictReader(f))
    assert [r["variant"] for r in rows] == ["theta_d_100", "theta_d_200"]
    assert all(r["train/step_mean"] == "2" and r["train/step_n"] == "1" for r in rows)
    assert "eval/affordance_sim/SR_mean" in rows[0]
    md = open(s["md"]).read()
    assert "| theta_d_100 | reward.theta_d=100 |" in md and "| theta_d_200 | reward.theta_d=200 |" in md
    assert "eval/affordance_sim/SR" in md and "train/reward/total" in md and "mean ± std" in md
    names = sorted(os.path.basename(p) for p in s["png"])
    assert names == ["smoke_reward_curves.png", "smoke_vs_theta_d.png"]
    for p in s["png"]:
        with open(p, "rb") as f:
            head = f.read(8)
        assert head == PNG_MAGIC and os.path.getsize(p) > 1000
    assert "## smoke" in open(out["report_md"]).read()
    with pytest.raises(ValueError, match="no finished run"):
        build_report(str(tmp_path / "report"))


@pytest.mark.e2e
def test_parallel_jobs_report_failed_runs_with_their_logs(assets, tmp_path):
    # Two subprocess runs whose model directory does not exist: both are started, both fail, and the
    # error names each run and its log (which holds the trainer's message). The default "answer" parser:
    # the workers are fresh processes without the toy parser.
    bad = dict(assets, model_path=str(tmp_path / "no_model"))
    runs = plan(f"{SWEEPS}:tiny", "smoke", str(tmp_path / "root"), set_overrides=bad, eval_config="none")
    finished = []
    with pytest.raises(SweepRunError) as err:
        run_sweep(runs, jobs=2, on_done=finished.append)
    assert finished == []  # a failed run is never reported done (nor archived)
    for r in runs:
        assert f"{r.variant}/seed_0 (exit 1, log {r.workdir}/sweep.log)" in str(err.value)
        assert "model directory not found" in open(os.path.join(r.workdir, "sweep.log")).read()
        assert not os.path.exists(os.path.join(r.workdir, "results.json"))


def test_standin_preparation_is_shared_only_between_equal_data_settings(tmp_path):
    # Reward-only variants share one model/data/SFT directory; a seed or an SFT change gets its own.
    runs = plan(SWEEPS, "theta_d", str(tmp_path), seeds=2)
    fps = {(r.variant, r.seed): runner_mod.prep_fingerprint(runner_mod.build_config(r)) for r in runs}
    assert len({fp for (_, seed), fp in fps.items() if seed == 0}) == 1
    assert fps[("theta_d_100", 0)] != fps[("theta_d_100", 1)]
    other = plan(SWEEPS, "theta_d", str(tmp_path), set_overrides={"sft.steps": 7})[0]
    assert runner_mod.prep_fingerprint(runner_mod.build_config(other)) != fps[("theta_d_100", 0)]
    evals = plan(SWEEPS, "theta_d", str(tmp_path), set_overrides={"pipeline.eval.num_samples": 3})[0]
    assert runner_mod.prep_fingerprint(runner_mod.build_config(evals)) == fps[("theta_d_100", 0)]
    # The workflow is chosen once per config: a `pipeline` block makes it the stand-in's; a plain trainer
    # config (configs/tiny.py) has nothing to prepare.
    config = runner_mod.build_config(runs[0])
    assert workflow_for(config) is STANDIN
    cfg = STANDIN.validate(config)
    trainer = STANDIN.train_config(cfg, {"warm": "/prep/sft/model", "train": "/prep/data/train"})
    assert type(trainer) is TrainConfig and trainer.model_path == "/prep/sft/model"
    assert trainer.data.dataset_dirs == "/prep/data/train" and trainer.reward == cfg.reward
    with pytest.raises(ValueError, match="needs its preparation"):
        STANDIN.train_config(cfg, None)
    tiny = runner_mod.build_config(plan(f"{SWEEPS}:tiny", "smoke", str(tmp_path))[0])
    assert workflow_for(tiny) is GRPO and runner_mod.prep_fingerprint(tiny) is None
    assert GRPO.train_config(GRPO.validate(tiny), None) == GRPO.validate(tiny) and not GRPO.has_heldout


@pytest.mark.e2e
def test_a_run_with_the_config_of_a_finished_one_reuses_it(tiny_sweep, toy_set, tmp_path, monkeypatch):
    """The shared baseline trains once: another sweep's variant with the same full config (and eval config)
    copies the finished run's results and metrics instead of training again."""
    root, runs, _ = tiny_sweep
    cfg = tmp_path / "again.py"
    cfg.write_text(
        "import importlib.util\n"
        f"_s = importlib.util.spec_from_file_location('_base', {SWEEPS!r})\n"
        "_m = importlib.util.module_from_spec(_s)\n_s.loader.exec_module(_m)\n"
        "get_config, get_eval_config = _m.get_config, _m.get_eval_config\n"
        "def sweep_again(add, arg=''):\n"
        "    add(name='same_as_200', **{'reward.theta_d': 200.0})\n"
    )

    def no_training(*a, **k):
        raise AssertionError("a twin of a finished run must not train")

    monkeypatch.setattr("navimaster_jax.train.loop.train_and_evaluate", no_training)
    again = plan(f"{cfg}:tiny", "again", root, set_overrides=toy_set, eval_set=EVAL_SET)
    assert run_sweep(again, jobs=1)["ran"] == ["same_as_200/seed_0"]
    res = json.load(open(os.path.join(again[0].workdir, "results.json")))
    twin = json.load(open(os.path.join(runs[1].workdir, "results.json")))
    assert (
        res["reused_from"] == runs[1].workdir and res["variant"] == "same_as_200" and res["sweep"] == "again"
    )
    assert res["fingerprint"] == twin["fingerprint"] and res["train"] == twin["train"]
    assert read_metrics(again[0].workdir) == read_metrics(runs[1].workdir)
    # A different value is a different run: it is not matched to the finished one.
    other = plan(
        f"{cfg}:tiny",
        "again",
        root,
        set_overrides={**toy_set, "reward.lambdas": (0.1, 1.0, 2.0)},
        eval_set=EVAL_SET,
    )[0]
    assert (
        runner_mod.find_twin(other, runner_mod.run_fingerprint(other, runner_mod.build_config(other))) is None
    )


def test_sft_follows_the_mix_ratio_in_the_preparation_fingerprint(tmp_path):
    runs = plan(SWEEPS, "data_ratio", str(tmp_path))
    fps = [runner_mod.prep_fingerprint(runner_mod.build_config(r)) for r in runs]
    assert (
        len(set(fps)) == 4
    )  # each ratio warm-starts from its own SFT (configs/standin.py follows the ratio)
    fixed = plan(SWEEPS, "data_ratio", str(tmp_path), set_overrides={"sft.follow_mix_ratio": False})
    assert len({runner_mod.prep_fingerprint(runner_mod.build_config(r)) for r in fixed}) == 1
    # The report setting: one preparation for every seed (pipeline.prep_seed), GRPO seeds differ.
    report = plan(f"{SWEEPS}:report", "theta_d", str(tmp_path), seeds=2)
    assert len({runner_mod.prep_fingerprint(runner_mod.build_config(r)) for r in report}) == 1
    assert {int(runner_mod.build_config(r).seed) for r in report} == {0, 1}
    assert runner_mod.build_eval_config(report[0]) is None


def test_heldout_is_judged_by_the_base_reward_and_refreshed(tmp_path):
    """Every variant's held-out answers are scored with the sweep's BASE reward (θd = 70 px here, not the
    variant's 35 px), and finished runs from before that protocol take a twin's refreshed numbers."""
    runs = plan(SWEEPS, "theta_d", str(tmp_path))
    assert runner_mod.build_config(runs[0]).reward.theta_d == 35.0
    assert runner_mod.base_config(runs[0]).reward.theta_d == 70.0
    twin_dir = str(tmp_path / "elsewhere" / "theta_d_200" / "seed_0")
    write_json(
        os.path.join(twin_dir, "results.json"),
        {
            "heldout": {"mean_reward": 0.5},
            "heldout_protocol": runner_mod.HELDOUT_PROTOCOL,
            "heldout_reward": {"theta_d": 70.0},
        },
    )
    stale = {"variant": "theta_d_100", "heldout": {"mean_reward": 0.9}, "reused_from": twin_dir}
    write_json(os.path.join(runs[0].workdir, "results.json"), stale)
    assert runner_mod.refresh_heldout(runs[0], log=lambda s: None)
    fresh = read_results(runs[0].workdir)
    assert (
        fresh["heldout"] == {"mean_reward": 0.5} and fresh["heldout_protocol"] == runner_mod.HELDOUT_PROTOCOL
    )
    assert fresh["variant"] == "theta_d_100"
    assert not runner_mod.refresh_heldout(runs[0], log=lambda s: None)  # current: nothing to do


def test_moving_average_by_hand():
    from navimaster_jax.workflows.sweeps.report import moving_average

    assert moving_average([1.0, 3.0, 5.0, 7.0], 2) == [1.0, 2.0, 4.0, 6.0]
    assert moving_average([2.0], 5) == [2.0] and moving_average([], 3) == []


def test_the_start_model_is_evaluated_once_per_preparation_with_the_base_reward(tmp_path, monkeypatch):
    """Every run's heldout_before is the preparation's warm start (the base or the SFT model) scored with the
    sweep's base reward, cached in the shared ROOT/_prep/<fp>/eval/: one evaluation for all variants and
    seeds, so each run's after − before pairs the same samples."""
    import dataclasses

    runs = plan(f"{SWEEPS}:base", "theta_d", str(tmp_path), seeds=2)
    assert len(runs) == 8
    prep = {
        "dir": str(tmp_path / "_prep" / "fp"),
        "warm": "WARM",
        "standin": "S",
        "train": "T",
        "heldout": "H",
    }
    monkeypatch.setattr(runner_mod, "prepare_shared", lambda r, log=print: dataclasses.replace(r, prep=prep))
    calls = []

    def heldout(cfg, base, prep_, export, cache, log):
        calls.append((export, cache, base.reward.theta_d, cfg.reward.theta_d))
        return {"grounding_success_rate": 0.25}

    monkeypatch.setattr(STANDIN, "heldout", heldout)
    for r in runs:
        assert runner_mod.heldout_start(r, log=lambda s: None) == {"grounding_success_rate": 0.25}
    cache = os.path.join(prep["dir"], "eval", "heldout_before.json")
    assert {c[:3] for c in calls} == {("WARM", cache, 70.0)}  # the start model, the base θd, one cache
    assert {c[3] for c in calls} == {35.0, 70.0, 105.0, 140.0}  # each run's own config otherwise
    assert runner_mod.heldout_start(plan(f"{SWEEPS}:tiny", "smoke", str(tmp_path))[0]) is None  # plain GRPO


def test_run_sweep_prepares_each_shared_preparation_once(tmp_path, monkeypatch):
    import dataclasses

    runs = plan(f"{SWEEPS}:base", "theta_d", str(tmp_path), seeds=2)  # 8 runs, one preparation
    calls, ran = [], []

    def prepare(r, log=print):
        calls.append(r.variant)
        return dataclasses.replace(r, prep={"dir": str(tmp_path / "_prep" / "fp"), "warm": "W"})

    monkeypatch.setattr(runner_mod, "prepare_shared", prepare)
    monkeypatch.setattr(runner_mod, "run_one", lambda r, log=print: ran.append(r.prep["warm"]))
    runner_mod.run_sweep(runs, jobs=1, log=lambda s: None)
    assert len(calls) == 1 and ran == ["W"] * 8


def test_a_switched_off_later_block_leaves_the_run_fingerprint_alone(tmp_path):
    run = plan(f"{SWEEPS}:base", "baseline", str(tmp_path))[0]
    config = runner_mod.build_config(run)
    before = runner_mod.run_fingerprint(run, config)
    assert not config.rollout.dynamic_sampling.enabled
    del config.rollout["dynamic_sampling"]  # a config from before the block existed
    assert runner_mod.run_fingerprint(run, config) == before
    config = runner_mod.build_config(run)
    config.rollout.dynamic_sampling.enabled = True
    assert runner_mod.run_fingerprint(run, config) != before


def test_an_unused_lora_block_leaves_the_run_fingerprint_alone(tmp_path):
    run = plan(f"{SWEEPS}:base", "baseline", str(tmp_path))[0]
    config = runner_mod.build_config(run)
    before = runner_mod.run_fingerprint(run, config)
    assert config.optim.trainable != "lora"
    del config.optim["lora"]  # a config from before optim.lora existed
    assert runner_mod.run_fingerprint(run, config) == before
    config = runner_mod.build_config(run)
    config.optim.trainable = "lora"
    assert runner_mod.run_fingerprint(run, config) != before


def test_the_export_and_the_start_model_answer_one_loaded_heldout_set(tmp_path, monkeypatch):
    from navimaster_jax.workflows import kinds
    from navimaster_jax.workflows import standin as standin_mod

    loads, answered = [], []
    monkeypatch.setattr(standin_mod, "load_samples", lambda cfg, m, d: loads.append(d) or list(range(10)))

    class Evaluator:
        def __init__(self, cfg, samples, reward, log):
            self.samples = samples

        def __call__(self, model, cache):
            answered.append((model, tuple(self.samples)))
            return {}

    monkeypatch.setattr(standin_mod, "HeldoutEvaluator", Evaluator)
    wf = kinds.StandinWorkflow()
    run = plan(f"{SWEEPS}:base", "baseline", str(tmp_path))[0]
    cfg = wf.validate(runner_mod.build_config(run))
    prep = {"standin": "S", "heldout": "H"}
    for model in ("export", "base"):
        wf.heldout(cfg, cfg, prep, model, "cache", log=None)
    assert loads == ["H"] and [m for m, _ in answered] == ["export", "base"]
    assert answered[0][1] == answered[1][1]
    wf.heldout(cfg, cfg, {"standin": "S", "heldout": "H2"}, "export", "cache", log=None)
    assert loads == ["H", "H2"]  # another held-out set is loaded


def test_the_online_family_gives_each_variant_the_offline_budget_of_responses(tmp_path):
    import importlib.util

    spec = importlib.util.spec_from_file_location("_sweeps_cfg", SWEEPS)
    sweeps_cfg = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(sweeps_cfg)
    runs = plan(f"{SWEEPS}:base", "online", str(tmp_path))
    assert [r.variant for r in runs] == ["offline", "online_step", "online_episode", "online_gigpo"]
    configs = [runner_mod.build_config(r) for r in runs]  # validated: an online block the trainer accepts
    offline, online = configs[0], configs[1:]
    assert not offline.online.enabled and offline.total_steps == 800
    per_step = offline.rollout.prompts_per_rollout * offline.rollout.group_size
    for c, mode in zip(online, ("step", "episode", "gigpo")):
        assert c.online.enabled and c.online.advantage.mode == mode and c.online.group_size == 5
        assert c.total_steps * sweeps_cfg.ONLINE_ROWS_PER_STEP == pytest.approx(800 * per_step, rel=0.01)
        assert c.online.gui.scale == 0.2 and c.online.embodied.camera.width == 448  # the base's frames
    fps = {runner_mod.run_fingerprint(r, c) for r, c in zip(runs, configs)}
    assert len(fps) == 4
    # Every variant, offline included, is judged closed loop (the family's own evaluator, eval_online):
    # GUI task success and ObjectNav SR / SPL in held-out worlds; the other families keep the base's none.
    for r in runs:
        ev = runner_mod.build_eval_config(r)
        assert ev.suites == "gui_sim_loop,objectnav" and ev.objectnav.num_episodes == 240
        assert ev.objectnav.max_steps == 40 and ev.gui_sim.num_tasks == 180
        for n, p in ((ev.gui_sim.num_tasks, 0.2), (ev.objectnav.num_episodes, 0.3)):
            assert (p * (1 - p) / n) ** 0.5 <= 0.03  # issue #13 §3: SE ≤ 3 points at these success rates
    base = plan(f"{SWEEPS}:base", "baseline", str(tmp_path))[0]
    assert runner_mod.build_eval_config(base) is None
    assert runner_mod.build_config(base).to_dict() == configs[0].to_dict()  # the same training as offline
    assert runner_mod.run_fingerprint(base, runner_mod.build_config(base)) not in fps  # but not its twin
    # --eval_config still decides over a family's evaluator.
    none = plan(f"{SWEEPS}:base", "online", str(tmp_path), eval_config="none")
    assert runner_mod.build_eval_config(none[0]) is None


def test_a_subset_of_variants_runs_alone_and_keeps_the_family_in_sweep_json(tmp_path):
    """--variants: only the named variants are planned, in the family's order; unknown names fail with the
    family's list; sweep.json keeps the variants and seeds an earlier run of the family listed."""
    root = str(tmp_path)
    runs = plan(f"{SWEEPS}:base", "reward_zoo", root, seeds=2, variants=["hit", "dense"])
    assert [runner_mod.label(r) for r in runs] == ["dense/seed_0", "dense/seed_1", "hit/seed_0", "hit/seed_1"]
    with pytest.raises(
        SweepError, match=r"\['gauss'\] not in sweep 'reward_zoo'; it has \['dense', 'gaussian'"
    ):
        plan(f"{SWEEPS}:base", "reward_zoo", root, variants=["dense", "gauss"])
    with pytest.raises(SweepError, match=r"none given"):
        plan(f"{SWEEPS}:base", "reward_zoo", root, variants=[])
    earlier = {
        "variants": [{"name": "gaussian", "overrides": {"reward.variant": "gaussian"}}],
        "seeds": [0, 1, 2],
    }
    os.makedirs(os.path.join(root, "reward_zoo"))
    json.dump(earlier, open(os.path.join(root, "reward_zoo", "sweep.json"), "w"))
    for r in runs:  # finished runs are skipped: run_sweep only writes sweep.json
        os.makedirs(r.workdir)
        json.dump(
            {"overrides": runner_mod.spec_mod.jsonable(dict(r.overrides))},
            open(r.workdir + "/results.json", "w"),
        )
    out = run_sweep(runs[:2], jobs=1, log=lambda _: None)
    assert out == {"skipped": ["dense/seed_0", "dense/seed_1"], "ran": []}
    meta = json.load(open(os.path.join(root, "reward_zoo", "sweep.json")))
    assert [v["name"] for v in meta["variants"]] == ["gaussian", "dense"] and meta["seeds"] == [0, 1, 2]
    assert meta["variants"][1]["overrides"] == {"reward.variant": "dense"}


def test_run_parallel_calls_on_done_for_each_run_that_finished(tmp_path, monkeypatch):
    """Subprocess runs: on_done gets a run only when its process exited 0 and wrote results.json."""
    import subprocess

    from navimaster_jax.workflows.sweeps import parallel

    def fake_spawn(run, env):
        os.makedirs(run.workdir, exist_ok=True)
        code = {
            "ok": "open('results.json', 'w').write('{}')",
            "crash": "raise SystemExit(3)",
            "silent": "pass",
        }
        logf = open(os.path.join(run.workdir, "sweep.log"), "a")
        return subprocess.Popen([sys.executable, "-c", code[run.variant]], cwd=run.workdir), logf

    monkeypatch.setattr(parallel, "spawn", fake_spawn)
    runs = [
        runner_mod.RunSpec("c.py", "s", v, 0, {}, {}, str(tmp_path / v / "seed_0"))
        for v in ("ok", "crash", "silent")
    ]
    finished = []
    failed = parallel.run_parallel(runs, 2, log=lambda _: None, poll_s=0.05, on_done=finished.append)
    assert [r.variant for r in finished] == ["ok"]
    assert [f.split(" ")[0] for f in failed] == ["crash/seed_0", "silent/seed_0"]
