"""Base pretraining (workflows/base.py): the compact prompt style, the GUI grounding source, the config and
its fingerprint, and a tiny base run that learns (slow)."""

from __future__ import annotations

import dataclasses
import importlib.util
import itertools
import json
import os

import numpy as np
import pytest

from navimaster_jax.actions import ActionType, Domain, parse_response
from navimaster_jax.data import prompts
from navimaster_jax.data.gui_sources import gui_grounding_source
from navimaster_jax.data.samples import samples_from_trajectory
from navimaster_jax.data.trajectory import Sample
from navimaster_jax.envs.gui.layout import inside
from navimaster_jax.models import tokenizer
from navimaster_jax.workflows import base

ROOT = os.path.join(os.path.dirname(__file__), "..")


def _config_file(name: str):
    """configs/<name>.py as a module."""
    spec = importlib.util.spec_from_file_location(f"_cfg_{name}", os.path.join(ROOT, "configs", f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _sample(task: str, history=()) -> Sample:
    from navimaster_jax.actions import Action

    return Sample(
        instruction="Open Maps",
        history=list(history),
        image=np.zeros((480, 216, 3), np.uint8),
        action=Action(ActionType.CLICK, point=(10.0, 20.0)),
        domain=Domain.GUI if task == "gui" else Domain.EMBODIED,
        task=task,
        source="gui_sim",
        episode_id="e",
        step_index=0,
    )


def test_prompt_styles_agree_and_compact_prompts_are_short():
    from navimaster_jax.actions import Action

    assert prompts.PROMPT_STYLES == tokenizer.KNOWN_PROMPT_STYLES
    hist = [("tap it", Action(ActionType.CLICK, point=(100.0, 200.0)))]
    for task in prompts.TASK_KINDS:
        s = _sample(task, hist if task != "affordance" else ())
        paper = prompts.prompt_text(s, scale=(0.5, 0.5))
        compact = prompts.prompt_text(s, scale=(0.5, 0.5), style="compact")
        assert len(compact) * 4 < len(paper), task  # ≈40 text tokens instead of ≈630 (GUI)
        assert compact.count(prompts.IMAGE_PLACEHOLDER) == 1 and "Open Maps" in compact
        assert "<think>" in compact and "<answer>" in compact
        if task != "affordance":  # the history, in the model's frame, as in the paper style
            assert '"point": [50, 100]' in compact and "tap it" in compact
        offered = [a.name.lower() for a in prompts.prompt_actions(s)]
        assert all(name in compact for name in offered), (task, offered)
    gui = prompts.prompt_text(_sample("gui"), style="compact", extra_gui_actions=True)
    assert "open_app" in gui and "wait" in gui
    msgs = prompts.build_messages(_sample("gui"), style="compact")
    assert [c["type"] for c in msgs[0]["content"]] == ["image", "text"]  # the image opens the prompt
    with pytest.raises(ValueError, match="prompt style must be one of"):
        prompts.prompt_text(_sample("gui"), style="short")


def test_prompt_style_file_round_trip_and_errors(tmp_path):
    assert tokenizer.read_prompt_style(tmp_path) == "paper"  # no file: the paper's templates
    tokenizer.write_prompt_style(tmp_path, "compact")
    assert tokenizer.read_prompt_style(tmp_path) == "compact"
    (tmp_path / tokenizer.PROMPT_STYLE_FILE).write_text('{"style": "terse"}')
    with pytest.raises(ValueError, match=r"navimaster_prompt\.json.*'terse'"):
        tokenizer.read_prompt_style(tmp_path)
    (tmp_path / tokenizer.PROMPT_STYLE_FILE).write_text("not json")
    with pytest.raises(ValueError, match=r"navimaster_prompt\.json: not a JSON object"):
        tokenizer.read_prompt_style(tmp_path)
    with pytest.raises(ValueError, match="prompt style must be one of"):
        tokenizer.write_prompt_style(tmp_path, "terse")


def test_empty_thought_answers_parse_with_the_format_intact():
    answer = '<think></think><answer>[{"action": "click", "point": [3, 4]}]</answer>'
    parsed = parse_response(answer)
    assert parsed.status.name == "OK" and parsed.action.point == (3.0, 4.0)


def test_gui_grounding_source_points_at_the_named_element():
    conf = {"gui": {"scale": 0.2, "resolutions": [(1080, 2400), (1080, 1920)]}}
    first = list(itertools.islice(gui_grounding_source(conf, 3, 0), 12))
    again = list(itertools.islice(gui_grounding_source(conf, 3, 5), 3))  # resumed at episode 5
    for a, b in zip(first[5:8], again, strict=True):
        assert a.episode_id == b.episode_id and a.instruction == b.instruction
        assert np.array_equal(a.steps[0].image, b.steps[0].image)
    sizes = set()
    for traj in first:
        (step,) = traj.steps
        assert traj.source == "gui_grounding" and traj.domain == Domain.GUI
        assert step.action.type == ActionType.CLICK and inside(step.target_box, *step.action.point)
        assert traj.instruction.split('"')[1]  # 'Click "<label>".': a non-empty label
        sizes.add(step.image.shape)
        (s,) = samples_from_trajectory(traj)
        assert s.task == "gui" and s.target_box == step.target_box
    assert sizes == {(480, 216, 3), (384, 216, 3)}  # both phones drawn
    assert len({t.instruction for t in first}) > 6  # different screens, different elements


def test_base_config_fingerprint_and_errors(tmp_path):
    cfg = base.BaseConfig(train_sources={"gui_grounding": 4})
    assert base.fingerprint(cfg) == base.fingerprint(base.BaseConfig(train_sources={"gui_grounding": 4}))
    other = dataclasses.replace(cfg, weight_seed=1)
    assert base.fingerprint(other) != base.fingerprint(cfg)
    assert base.base_dir(cfg, str(tmp_path)).endswith(f"standin-{base.fingerprint(cfg)}")
    # The corpus is keyed by its own fields only: a base with other training settings shares it.
    longer = dataclasses.replace(cfg, pretrain=dataclasses.replace(cfg.pretrain, steps=999))
    assert base.corpus_dir(longer, "r") == base.corpus_dir(cfg, "r") and base.base_dir(
        longer, "r"
    ) != base.base_dir(cfg, "r")
    # The checkpoint interval does not change the weights a pretraining ends with, so not the base either.
    resumable = dataclasses.replace(cfg, pretrain=dataclasses.replace(cfg.pretrain, checkpoint_every=100))
    assert base.fingerprint(resumable) == base.fingerprint(cfg)
    bigger = dataclasses.replace(cfg, train_sources={"gui_grounding": 5})
    assert base.corpus_dir(bigger, "r") != base.corpus_dir(cfg, "r")
    with pytest.raises(ValueError, match=r"config\.train_sources\.gui_grund.*did you mean 'gui_grounding'"):
        base.BaseConfig(train_sources={"gui_grund": 4})
    with pytest.raises(ValueError, match="prompt_style"):
        base.BaseConfig(prompt_style="terse")
    with pytest.raises(ValueError, match="embodied_sizes"):
        base.BaseConfig(embodied_sizes=((20, 20),))
    with pytest.raises(ValueError, match="corpus would be empty"):
        base.build_base(base.BaseConfig(), str(tmp_path))
    # Episodes are split evenly over the shards (one per GUI scale, one per camera frame).
    shards = base._shards(
        base.BaseConfig(gui_scales=(0.1, 0.2), embodied_sizes=((224, 224), (336, 252), (252, 336))),
        {"gui_grounding": 5, "embodied_affordance": 7},
        seed=0,
    )
    assert [n for n, _ in shards] == [
        "gui_0.1",
        "gui_0.2",
        "embodied_224x224",
        "embodied_336x252",
        "embodied_252x336",
    ]
    assert [sum(c["sources"].values()) for _, c in shards] == [3, 2, 3, 2, 2]
    assert shards[3][1]["embodied"]["camera"]["width"] == 336 and shards[1][1]["gui"]["scale"] == 0.2


@pytest.mark.slow
def test_tiny_base_pretraining_learns(tmp_path, xla_optimized):
    # The configs/base.py:tiny setting with one frame per domain: the loss falls and the held-out grounding
    # success (greedy, θd) rises above the random initialisation's on every family it evaluates.
    from navimaster_jax import schema

    cfg = schema.from_config(base.BaseConfig, _config_file("base").get_config("tiny"))
    report = base.build_base(cfg, str(tmp_path), log=lambda s: None)
    assert report["loss_last"] < 0.5 * report["loss_first"]
    init, trained = report["init"]["grounding_success"], report["base"]["grounding_success"]
    assert set(trained) == {"gui", "navigation", "affordance"}
    assert sum(trained.values()) > sum(init.values())
    assert report["base"]["all"]["format_rate"] > report["init"]["all"]["format_rate"]
    stored = json.loads(open(os.path.join(base.base_dir(cfg, str(tmp_path)), "report.json")).read())
    assert stored["fingerprint"] == base.fingerprint(cfg)
    again = base.build_base(cfg, str(tmp_path), log=lambda s: None)  # reused, not rebuilt
    assert again == stored
    shipped = base.ship_base(again, str(tmp_path / "ship"), "python experiments/base.py --config=x")
    assert json.load(open(os.path.join(shipped, "fingerprint.json"))) == json.load(
        open(os.path.join(base.base_dir(cfg, str(tmp_path)), "fingerprint.json"))
    )
    assert os.path.exists(os.path.join(shipped, "model.safetensors"))
    note = open(os.path.join(shipped, "REBUILD.md")).read()
    assert base.fingerprint(cfg) in note and "python experiments/base.py --config=x" in note
    assert str(trained) in note  # the held-out grounding it ships with


@pytest.mark.slow
def test_encoder_reads_the_style_and_load_weights_refuses_another(tmp_path):
    import shutil

    from navimaster_jax.models.policy import Policy
    from navimaster_jax.models.standin import write_standin

    paper = write_standin(tmp_path / "paper", preset="tiny")
    compact = str(tmp_path / "compact")
    shutil.copytree(paper, compact)
    tokenizer.write_prompt_style(compact, "compact")
    assert tokenizer.PromptEncoder.from_pretrained(compact).prompt_style == "compact"
    policy = Policy.from_pretrained(paper)
    assert policy.encoder.prompt_style == "paper"
    with pytest.raises(ValueError, match=r"prompt style 'compact' differs from the loaded policy's 'paper'"):
        policy.load_weights(compact)
    policy.load_weights(paper)  # the same style: accepted


def test_shipped_base_is_the_one_configs_base_builds():
    # assets/base_standin (make base) must be the base of the current configs/base.py: its fingerprint is the
    # config's, the base preset of configs/standin.py starts from it, and it stays under 20 MB.
    from navimaster_jax import schema

    shipped = os.path.join(ROOT, "assets", "base_standin")
    cfg = schema.from_config(base.BaseConfig, _config_file("base").get_config(""))
    with open(os.path.join(shipped, "fingerprint.json")) as f:
        assert json.load(f)["fingerprint"] == base.fingerprint(cfg), (
            "assets/base_standin is stale: run make base"
        )
    assert os.path.realpath(
        _config_file("standin").get_config("base").pipeline.base_model
    ) == os.path.realpath(shipped)
    size = sum(os.path.getsize(os.path.join(shipped, n)) for n in os.listdir(shipped))
    assert size < 20 * 2**20, size
    assert tokenizer.read_prompt_style(shipped) == "compact"
    with open(os.path.join(shipped, "REBUILD.md")) as f:
        assert "experiments/base.py --config=configs/base.py" in f.read()
