"""Every shipped config file in configs/ against its schema (config building only, no model, no data).

For each config: it validates with its schema; a typo inserted next to EVERY key of the tree (found by
walking the ConfigDict, so no block can be missed) is refused with the dotted path and the real name
suggested; a wrong-typed value at every key is refused naming the field. Then the config-argument parser:
unknown presets and unknown `key=value` keys fail with a suggestion, typed pairs are applied.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import importlib.util
import os
import typing

import ml_collections
import pytest

from navimaster_jax import schema
from navimaster_jax.data import collect  # also registers the built-in collection sources
from navimaster_jax.data.collect_config import CollectConfig, EmbodiedConfig
from navimaster_jax.data.embodied_episodes import EpisodeConfig
from navimaster_jax.envs.embodied.simulator import SimConfig
from navimaster_jax.eval import runner
from navimaster_jax.eval.config import SUITES, EvalConfig
from navimaster_jax.train.config import TrainConfig
from navimaster_jax.workflows.base import BaseConfig
from navimaster_jax.workflows.config import StandinConfig

CONFIGS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "configs")


@functools.cache
def _module(name: str):
    # Config files are loaded by path, as config_flags and the sweep runner do.
    path = os.path.join(CONFIGS, f"{name}.py")
    spec = importlib.util.spec_from_file_location(f"_test_configs_{name}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _trainer_schema(config: ml_collections.ConfigDict) -> type:
    return StandinConfig if "pipeline" in config else TrainConfig  # the workflow rule (workflows/kinds.py)


# (file in configs/, function, arg); the schema follows from the file (and the pipeline block for trainers).
_SWEEPS = _module("sweeps")
CASES = [
    *[("standin", "get_config", a) for a in ("", "quick", "tiny", "base")],
    *[("tiny", "get_config", a) for a in ("", "nokl")],
    *[("online_standin", "get_config", a) for a in ("", "quick", "tiny")],
    *[("navimaster_7b", "get_config", a) for a in ("", "public_layout")],
    *[("sweeps", "get_config", a) for a in _SWEEPS.ARGS],
    *[("sweeps", "get_eval_config", a) for a in _SWEEPS.ARGS if _SWEEPS.get_eval_config(a) is not None],
    *[("collect", "get_config", a) for a in ("", "quick")],
    *[("eval_standin", "get_config", a) for a in ("", "quick")],
    *[("base", "get_config", a) for a in ("", "small", "tiny")],
]
IDS = [f"{f}.py:{fn}({a!r})" for f, fn, a in CASES]


@functools.cache
def _build(file: str, fn: str, arg: str) -> tuple[ml_collections.ConfigDict, type]:
    config = getattr(_module(file), fn)(arg)
    if file == "collect":
        cls = CollectConfig
    elif file == "eval_standin" or fn == "get_eval_config":
        cls = EvalConfig
    elif file == "base":
        cls = BaseConfig
    else:
        cls = _trainer_schema(config)
    return config, cls


def _keys(node: ml_collections.ConfigDict, prefix: tuple[str, ...] = ()):
    """The path of every key of the tree: blocks (nested ConfigDicts) and leaves alike."""
    for key in node.keys():
        yield (*prefix, key)
        if isinstance(node[key], ml_collections.ConfigDict):
            yield from _keys(node[key], (*prefix, key))


def _typo(key: str, siblings: list[str]) -> str:
    """`key` with one letter dropped ("grup_size") that is no sibling and whose nearest sibling is `key`."""
    order = sorted(range(len(key)), key=lambda i: abs(i - len(key) // 2))  # middle letters first
    for i in order:
        cand = key[:i] + key[i + 1 :]
        # cutoff 0.6: what schema.unknown_key_error uses
        near = difflib.get_close_matches(cand, siblings, n=1, cutoff=0.6)
        if cand and cand not in siblings and near == [key]:
            return cand
    raise AssertionError(f"no one-letter typo of {key!r} maps back to it among {siblings}")


def _node(tree: dict, path: tuple[str, ...]) -> dict:
    for part in path:
        tree = tree[part]
    return tree


def _dotted(path: tuple[str, ...]) -> str:
    return ".".join(("config", *path))


def test_every_config_file_is_covered():
    files = {f[:-3] for f in os.listdir(CONFIGS) if f.endswith(".py") and not f.startswith("_")}
    assert files == {f for f, _, _ in CASES}
    assert {a for f, fn, a in CASES if f == "sweeps" and fn == "get_config"} == set(_SWEEPS.ARGS)


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_config_validates(case):
    config, cls = _build(*case)
    cfg = schema.from_config(cls, config)
    assert isinstance(cfg, cls)
    if cls is CollectConfig:
        assert set(cfg.sources) <= set(collect.SOURCES)


# (kind of check, schema, path) already checked on an earlier config. For a config that validates, the outcome
# of a typo or a wrong type at a path depends only on the schema and that path (validation stops there), so a
# path shared by several configs of one schema (standin "" and sweeps "" are the same tree) is checked once:
# every path of every config is still checked, and the module stays fast.
_CHECKED: set[tuple[str, type, tuple[str, ...]]] = set()


def _new_paths(kind: str, config: ml_collections.ConfigDict, cls: type):
    for path in _keys(config):
        if (kind, cls, path) not in _CHECKED:
            yield path
            _CHECKED.add((kind, cls, path))  # reached only when the check of `path` passed


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_a_typo_anywhere_names_the_path_and_the_field(case):
    config, cls = _build(*case)
    assert len(list(_keys(config))) > 10
    for path in _new_paths("typo", config, cls):
        tree = config.to_dict()
        parent, key = _node(tree, path[:-1]), path[-1]
        typo = _typo(key, [str(k) for k in parent])
        parent[typo] = parent[key]
        with pytest.raises(schema.ConfigError) as err:
            schema.from_config(cls, tree)
        assert f"{_dotted((*path[:-1], typo))}: unknown field; did you mean {key!r}" in str(err.value), path


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_a_wrong_type_anywhere_names_the_field(case):
    config, cls = _build(*case)
    for path in _new_paths("type", config, cls):
        tree = config.to_dict()
        parent, key = _node(tree, path[:-1]), path[-1]
        # A string where a block is expected; a mapping where a value is (no scalar or list field takes one).
        parent[key] = "x" if isinstance(parent[key], dict) else {"wrong": "type"}
        with pytest.raises(schema.ConfigError, match=r"must be") as err:
            schema.from_config(cls, tree)
        assert str(err.value).startswith(f"{_dotted(path)} must be "), (path, str(err.value))


def _doc_gaps(cls: type, path: str = "config") -> list[str]:
    docs, gaps = schema.field_docs(cls), []
    for f in dataclasses.fields(cls):
        if not docs.get(f.name):
            gaps.append(f"{path}.{f.name}")
        tp = typing.get_type_hints(cls)[f.name]
        if dataclasses.is_dataclass(tp):
            gaps += _doc_gaps(tp, f"{path}.{f.name}")
    return gaps


@pytest.mark.parametrize("cls", [CollectConfig, EvalConfig])
def test_schemas_document_every_field_and_round_trip(cls):
    assert _doc_gaps(cls) == []
    assert schema.from_config(cls, schema.to_config_dict(cls())) == cls()


def test_schema_defaults_are_the_readers():
    e = EmbodiedConfig()
    assert e.sim_config() == SimConfig() and e.episode_config() == EpisodeConfig()  # defaults read from there
    assert tuple(runner.SUITES) == SUITES  # the eval schema names the runner's suites, in its order
    c = schema.from_config(CollectConfig, {"sources": {"gui_sim": 1}})  # a partial mapping: defaults filled
    assert c.thoughts.generator is None and c.gui_odyssey.root is None
    assert c.gui.resolutions == ((1080, 2400),)
    named = schema.from_config(CollectConfig, {"gui": {"resolutions": ["720x1280"]}})
    assert named.gui.resolutions == ((720, 1280),)


# ---- the config-argument parser -------------------------------------------------------------------------

PRESET_TYPOS = [
    ("standin", "quik", "quick"),
    ("tiny", "nokll", "nokl"),
    ("navimaster_7b", "public_layot", "public_layout"),
    ("collect", "quik", "quick"),
    ("eval_standin", "quik", "quick"),
    ("base", "smal", "small"),
]


@pytest.mark.parametrize(("file", "typo", "real"), PRESET_TYPOS)
def test_unknown_preset_is_refused_with_a_suggestion(file, typo, real):
    message = rf"configs/{file}\.py: unknown config argument {typo!r}; did you mean {real!r}"
    with pytest.raises(schema.ConfigError, match=message):
        _module(file).get_config(typo)


@pytest.mark.parametrize(
    ("file", "pair", "message"),
    [
        (
            "standin",
            "rollout.grup_size=3",
            "config.rollout.grup_size: unknown field; did you mean 'group_size'",
        ),
        ("standin", "rewrd=sparse", "'rewrd' is neither a knob; did you mean 'reward'"),
        (
            "tiny",
            "optim.learnin_rate=1e-3",
            "config.optim.learnin_rate: unknown field; did you mean 'learning_rate'",
        ),
        ("collect", "gui.scal=0.5", "config.gui.scal: unknown field; did you mean 'scale'"),
        ("collect", "embodied.camra.width=64", "config.embodied.camra: unknown field; did you mean 'camera'"),
        (
            "eval_standin",
            "gui_sim.num_taks=3",
            "config.gui_sim.num_taks: unknown field; did you mean 'num_tasks'",
        ),
        ("eval_standin", "seed=x", "config.seed must be an integer, got 'x'"),
    ],
)
def test_unknown_or_bad_pair_is_refused(file, pair, message):
    with pytest.raises(schema.ConfigError) as err:
        _module(file).get_config(f"quick,{pair}" if file != "tiny" else pair)
    assert message in str(err.value)
    if "unknown" in message:  # the file is named with the field
        assert str(err.value).startswith(f"configs/{file}.py: ")


def test_typed_pairs_are_applied():
    s = schema.from_config(StandinConfig, _module("standin").get_config("quick,reward.theta_h=None,seed=3"))
    assert s.reward.theta_h is None and s.seed == 3 and s.total_steps == 4  # the preset still applies
    b = schema.from_config(
        StandinConfig, _module("standin").get_config("data.prompt_buckets=(384,896),seed=1")
    )
    assert b.data.prompt_buckets == (384, 896) and b.seed == 1  # a comma inside brackets is the value's
    c = schema.from_config(
        CollectConfig,
        _module("collect").get_config(
            "quick,seed=2,gui.scale=0.5,gui.resolutions=1080x2400;720x1280,thoughts.generator=none"
        ),
    )
    assert (c.seed, c.gui.scale, c.gui.resolutions) == (2, 0.5, ((1080, 2400), (720, 1280)))
    assert c.thoughts.generator is None and c.embodied.camera.width == 320
    e = schema.from_config(
        EvalConfig,
        _module("eval_standin").get_config(
            "quick,suites=objectnav,affordance.limit=None,policy.greedy=false,android_control.path=/d/ac.jsonl"
        ),
    )
    assert e.suite_list == ("objectnav",) and e.affordance.limit is None and e.policy.greedy is False
    assert e.android_control.path == "/d/ac.jsonl" and e.android_control.limit_episodes == 2
