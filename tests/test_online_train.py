"""Online training in the trainer (train/online_loop.py, configs/online_standin.py:tiny): a 2-step run writes the
offline workdir with per-domain online metrics, a run resumed from its step-1 checkpoint ends with bitwise the
uninterrupted run's weights, tasks are a pure function of (seed, rollout step, group), bad configs fail first.

The tiny stand-in is declared compact (its 130×288 GUI prompt ≈180 tokens) and the tiny preset's camera takes
the GUI frame's size, so each jitted function compiles once; the toy parser (tests/toy.py) gives rewards that
differ inside groups, so the update has a signal.
"""

from __future__ import annotations

import importlib.util
import json
import os
import shutil

import numpy as np
import pytest
from PIL import Image
from safetensors.numpy import load_file
from toy import TOY_PARSER, tiny_assets

from navimaster_jax.actions import Domain
from navimaster_jax.data.embodied_episodes import ObjectNavEpisode
from navimaster_jax.envs.gui.tasks import Task
from navimaster_jax.models.tokenizer import write_prompt_style
from navimaster_jax.train.config import validate
from navimaster_jax.train.logger import read_metrics
from navimaster_jax.train.loop import train_and_evaluate
from navimaster_jax.train.online_loop import draw_group_task

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
STEPS = 2
_TIMING = ("time/", "perf/")


def _config(arg: str = "tiny"):
    path = os.path.join(ROOT, "configs", "online_standin.py")
    spec = importlib.util.spec_from_file_location("_online_standin_test", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.get_config(arg)


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    root = tmp_path_factory.mktemp("online_assets")
    src, _ = tiny_assets(root)
    out = str(root / "compact")
    shutil.copytree(src, out)
    write_prompt_style(out, "compact")
    return out


def _run_config(model_dir: str):
    c = _config("tiny")
    c.model_path, c.rollout.parser = model_dir, TOY_PARSER
    return c


@pytest.fixture(scope="module")
def online_run(model, tmp_path_factory):
    workdir = str(tmp_path_factory.mktemp("online_a"))
    return workdir, train_and_evaluate(_run_config(model), workdir)


def _strip(rows):
    return [{k: v for k, v in r.items() if not k.startswith(_TIMING)} for r in rows]


# ---- config and task drawing: no model ------------------------------------------------------------------


def test_the_presets_validate_and_train_one_step_per_rollout():
    for arg in ("", "quick", "tiny"):
        cfg = validate(_config(arg))
        assert cfg.online.enabled and cfg.updates_per_rollout == 1 and cfg.total_steps is not None
    cfg = validate(_config(""))
    assert cfg.model_path.endswith(os.path.join("assets", "base_standin")) and os.path.isdir(cfg.model_path)
    assert (cfg.online.group_size, cfg.online.advantage.mode, cfg.online.gui_groups) == (5, "gigpo", 2)


@pytest.mark.parametrize(
    "field,value,message",
    [
        (
            "rollout.dynamic_sampling.enabled",
            True,
            r"config\.rollout\.dynamic_sampling\.enabled must be False",
        ),
        ("total_steps", None, r"config\.total_steps must be set with config\.online\.enabled"),
        ("online.groups_per_rollout", 0, r"config\.online\.groups_per_rollout must be an integer ≥ 1"),
        ("online.gui_fraction", 1.5, r"config\.online\.gui_fraction must be a number in \[0, 1\]"),
        ("online.gui.kinds", ("switch", "fly"), r"config\.online\.gui\.kinds\[1\] must be one of"),
        ("online.gui.scale", 0.05, r"config\.online\.gui\.resolutions\[0\] at scale=0\.05"),
        ("online.success_radius", 0.0, r"config\.online\.success_radius must be a number > 0"),
    ],
)
def test_a_bad_online_config_fails_before_any_work(field, value, message, tmp_path):
    c = _config("tiny")
    *parents, leaf = field.split(".")
    node = c
    for p in parents:
        node = node[p]
    node[leaf] = value
    workdir = tmp_path / "never"
    with pytest.raises(ValueError, match=message):
        train_and_evaluate(c, workdir)
    assert not workdir.exists()  # refused before the workdir, the model or any simulator


@pytest.mark.slow
def test_group_tasks_are_a_pure_function_of_seed_step_and_group():
    cfg = validate(_config("quick"))  # B = 2: group 0 GUI, group 1 ObjectNav
    a = [draw_group_task(cfg, r, b) for r in (0, 1) for b in (0, 1)]
    assert [g.domain for g in a] == [Domain.GUI, Domain.EMBODIED] * 2
    assert isinstance(a[0].task, Task) and isinstance(a[1].task, ObjectNavEpisode)
    assert a[1].seed == a[1].task.scene_seed and all(0 <= g.seed < 2**31 for g in a)  # below the eval range
    again = draw_group_task(cfg, 1, 0)
    assert again.task == a[2].task and again.seed == a[2].seed and again.resolution == a[2].resolution
    emb = draw_group_task(cfg, 0, 1)
    assert emb.task.start == a[1].task.start and emb.seed == a[1].seed
    assert a[0].seed != a[2].seed  # each step draws new worlds
    other = validate(_config("quick,seed=1"))
    assert draw_group_task(other, 0, 0).seed != a[0].seed
    with pytest.raises(ValueError, match=r"group must be in \[0, online\.groups_per_rollout=2\)"):
        draw_group_task(cfg, 0, 2)


# ---- the trainer ----------------------------------------------------------------------------------------


@pytest.mark.e2e
@pytest.mark.slow
def test_an_online_run_writes_the_offline_workdir_with_per_domain_metrics(online_run, model):
    workdir, out = online_run
    assert out["step"] == STEPS
    rows = read_metrics(workdir)
    assert [r["step"] for r in rows] == [1, 2]  # one optimizer step per rollout step
    for key in (
        "online/success",
        "online/success/gui",
        "online/success/embodied",
        "online/episode_length/gui",
        "online/episode_length/embodied",
        "online/return",
        "online/anchor_fraction",
        "online/rows",
        "reward/total/gui",
        "reward/total/embodied",
        "parse/ok",
        "advantage/std",
        "loss/loss",
        "optim/grad_norm",
        "time/online/per_turn/sample_s",
        "time/online/per_turn/env_s",
        "time/online/env_share",
        "time/rollout_s",
        "time/update_s",
    ):
        assert all(key in r for r in rows), key
    assert "data/position" not in rows[0]  # no offline data schedule
    for r in rows:  # G = 2 episodes × 2 groups of ≤ 2 turns; every turn is a row
        assert r["online/episodes"] == 4 and 0 < r["online/rows"] == r["online/turns"] <= 8
        assert 1 <= r["online/episode_length/gui"] <= 2 and 1 <= r["online/episode_length/embodied"] <= 2
        assert r["perf/rollout_samples"] == r["online/rows"]
    assert any(r["advantage/std"] > 0 for r in rows)  # the toy parser: rewards differ within groups
    # Every turn row's prompt and image have one shape: the update and the sampler compile once.
    assert out["trace_counts"]["update/grad"] == 1 and out["trace_counts"]["sampler/decode"] == 1
    cfg = json.load(open(os.path.join(workdir, "config.json")))
    assert cfg["online"]["enabled"] and cfg["online"]["advantage"]["mode"] == "gigpo"
    assert sorted(int(s) for s in os.listdir(os.path.join(workdir, "checkpoints")) if s.isdigit()) == [1, 2]
    assert any(f.startswith("events") for f in os.listdir(os.path.join(workdir, "tensorboard")))
    strips = sorted(os.listdir(os.path.join(workdir, "filmstrips")))
    assert strips == [f"rollout_{r}_{d}.png" for r in range(STEPS) for d in ("embodied", "gui")]
    for name in strips:  # ≤ 2 frames of 288 px scaled to 240 px, 4 px apart, over the 8 px outcome bar
        w, h = Image.open(os.path.join(workdir, "filmstrips", name)).size
        assert h == 248 and 108 <= w <= 2 * 108 + 4
    new = load_file(os.path.join(out["export_dir"], "model.safetensors"))
    old = load_file(os.path.join(model, "model.safetensors"))
    assert max(float(np.abs(new[k] - old[k]).max()) for k in new) > 1e-4  # the weights moved


@pytest.mark.e2e
@pytest.mark.slow
def test_a_run_resumed_after_step_1_ends_bitwise_equal_to_the_uninterrupted_run(online_run, model, tmp_path):
    ref_dir, ref_out = online_run
    workdir = str(tmp_path / "resumed")
    # The workdir as a run killed after its step-1 checkpoint left it (the later files are the run's own).
    shutil.copytree(ref_dir, workdir, ignore=lambda d, names: [n for n in names if n in ("2", "export")])
    assert sorted(os.listdir(os.path.join(workdir, "checkpoints"))) == ["1"]
    out = train_and_evaluate(_run_config(model), workdir)
    assert out["step"] == STEPS
    assert _strip(read_metrics(workdir)) == _strip(read_metrics(ref_dir))  # rows 1 and 2, nothing duplicated
    new = load_file(os.path.join(out["export_dir"], "model.safetensors"))
    ref = load_file(os.path.join(ref_out["export_dir"], "model.safetensors"))
    assert set(new) == set(ref)
    for k in ref:  # bitwise: the same groups, the same sampler seeds, the same update
        np.testing.assert_array_equal(new[k], ref[k], err_msg=k)


def test_from_offline_names_an_export_or_fails_naming_the_knob(tmp_path):
    export = tmp_path / "offline" / "export"
    export.mkdir(parents=True)
    (export / "config.json").write_text("{}")
    assert _config(f"tiny,from_offline={tmp_path / 'offline'}").model_path == str(export)  # a trainer workdir
    assert _config(f"tiny,from_offline={export}").model_path == str(export)  # an exported model
    with pytest.raises(ValueError, match=r"from_offline=.*nowhere.* neither a finished trainer workdir"):
        _config(f"tiny,from_offline={tmp_path / 'nowhere'}")


@pytest.mark.e2e
@pytest.mark.slow
def test_offline_then_online_starts_from_the_offline_runs_export(online_run, tmp_path):
    # The fixture's run stands in for the offline one: any trainer workdir's export is a start.
    first_dir, first_out = online_run
    c = _config(f"tiny,from_offline={first_dir},total_steps=1")
    c.rollout.parser = TOY_PARSER
    out = train_and_evaluate(c, str(tmp_path / "then_online"))
    assert json.load(open(tmp_path / "then_online" / "config.json"))["model_path"] == first_out["export_dir"]
    start = load_file(os.path.join(first_out["export_dir"], "model.safetensors"))
    new = load_file(os.path.join(out["export_dir"], "model.safetensors"))
    moved = {k: float(np.abs(new[k] - start[k]).max()) for k in start}
    assert 0 < max(moved.values()) < 0.1  # one step from the export's weights (lr 1e-3), not from elsewhere
