"""Sweeps as code: loading a config file, expanding its `sweep_<name>(add)` into variants, overrides.

A sweep config file (configs/sweeps.py) holds, big_vision style::

    def get_config(arg): ...                 # the base run config (ml_collections)
    def get_eval_config(arg): ...            # optional: the evaluator's config for every run
    def sweep_theta_d(add):                  # one function per sweep family
        for px in (100, 200, 300, 400):
            add(name=f"theta_d_{px}", **{"reward.theta_d": px * 0.35})
    def eval_online(arg): ...                # optional: one family's own evaluator (here `online`'s),
                                             # used instead of get_eval_config for its runs

`expand(module, "theta_d")` calls the function with an `add` that records `Variant(name, overrides)`;
`apply_overrides(config, overrides)` writes the dotted fields into a copy of the base config and refuses
any field the config does not already have, so a typo fails before a run starts, naming the variant.
"""

from __future__ import annotations

import ast
import dataclasses
import importlib.util
import inspect
import os
import re
import sys
import types
from collections.abc import Mapping, Sequence
from typing import Any

import ml_collections

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")  # a variant name is a directory name


class SweepError(ValueError):
    """A bad sweep definition, config file or override (the message names it)."""


@dataclasses.dataclass(frozen=True)
class Variant:
    """One point of a sweep: a directory-safe name and its dotted-field overrides."""

    name: str
    overrides: Mapping[str, Any]


def split_config_arg(spec: str) -> tuple[str, str]:
    """Splits "configs/x.py:arg" into (path, arg); the arg may be empty.

    Args:
      spec: a config file path with an optional ":arg".

    Returns:
      (path, arg).
    """
    path, _, arg = spec.partition(".py:")
    if arg or spec.endswith(".py:"):
        return path + ".py", arg
    return spec, ""


def load_module(path: str) -> types.ModuleType:
    """Imports a config file by path (its directory need not be on sys.path).

    Args:
      path: a .py file.

    Returns:
      The module.

    Raises:
      SweepError: the file does not exist.
    """
    if not os.path.isfile(path):
        raise SweepError(f"--config: config file not found: {path}")
    name = "_sweep_cfg_" + re.sub(r"\W", "_", os.path.abspath(path))
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[name]
        raise
    return module


def sweep_names(module: types.ModuleType) -> list[str]:
    """The sweeps a config module defines (its `sweep_<name>` functions), sorted."""
    return sorted(
        k[len("sweep_") :] for k, v in vars(module).items() if k.startswith("sweep_") and callable(v)
    )


def expand(module: types.ModuleType, sweep: str, arg: str = "") -> list[Variant]:
    """Runs `module.sweep_<sweep>(add)` (or `(add, arg)`) and returns the variants it added, in order.

    Args:
      module: a loaded config module.
      sweep: the sweep name (without the `sweep_` prefix).
      arg: the config arg, passed to sweep functions that take a second parameter (e.g. to scale θd
        to the base config's image size).

    Returns:
      The variants.

    Raises:
      SweepError: unknown sweep, no variants, a bad or duplicate name, or an override key that is not
        a dotted name.
    """
    fn = getattr(module, f"sweep_{sweep}", None)
    if not callable(fn):
        raise SweepError(
            f"--sweep={sweep!r}: {module.__file__} has no sweep_{sweep}(add); "
            f"it defines {sweep_names(module)}"
        )
    variants: list[Variant] = []

    def add(*, name: str, **overrides: Any) -> None:
        if not isinstance(name, str) or not _NAME.match(name) or name.startswith("_"):
            raise SweepError(
                f"sweep {sweep!r}: variant name {name!r} must be a directory-safe name "
                f"(letters, digits, _ . -), not starting with '_'"
            )
        if any(v.name == name for v in variants):
            raise SweepError(f"sweep {sweep!r}: duplicate variant name {name!r}")
        for key in overrides:
            if not re.match(r"^[A-Za-z_]\w*(\.[A-Za-z_]\w*)*$", key):
                raise SweepError(
                    f"sweep {sweep!r}, variant {name!r}: override {key!r} is not a dotted field name"
                )
        variants.append(Variant(name, dict(overrides)))

    try:
        takes_arg = len(inspect.signature(fn).parameters) >= 2
    except (TypeError, ValueError):
        takes_arg = False
    fn(add, arg) if takes_arg else fn(add)
    if not variants:
        raise SweepError(f"sweep {sweep!r}: sweep_{sweep}(add) added no variant")
    return variants


def parse_assignment(text: str) -> tuple[str, Any]:
    """Parses a command-line override "a.b=value"; the value is a Python literal, else a string.

    Args:
      text: "dotted.field=value".

    Returns:
      (field, value).
    """
    key, sep, raw = text.partition("=")
    if not sep or not key.strip():
        raise SweepError(f"--set {text!r}: expected FIELD=VALUE, e.g. model_path=/tmp/model")
    try:
        value = ast.literal_eval(raw)
    except (ValueError, SyntaxError):
        value = raw
    return key.strip(), value


def apply_overrides(
    config: ml_collections.ConfigDict, overrides: Mapping[str, Any], *, where: str = ""
) -> ml_collections.ConfigDict:
    """A copy of `config` with each dotted field set; unknown fields are refused.

    Args:
      config: the base config.
      overrides: {"reward.theta_d": 100.0, ...}.
      where: names the source in errors (e.g. "sweep theta_d, variant theta_d_100").

    Returns:
      The new ConfigDict (the input is not modified).

    Raises:
      SweepError: a field the base config does not have, or a value of the wrong type.
    """
    out = ml_collections.ConfigDict(config.to_dict())
    prefix = f"{where}: " if where else ""
    for key, value in overrides.items():
        *parents, leaf = key.split(".")
        node = out
        for i, part in enumerate(parents):
            if not isinstance(node, ml_collections.ConfigDict) or part not in node:
                raise SweepError(
                    f"{prefix}unknown config field {key!r} (no block "
                    f"{'.'.join(parents[: i + 1])!r} in the base config)"
                )
            node = node[part]
        if not isinstance(node, ml_collections.ConfigDict) or leaf not in node:
            known = sorted(node.keys()) if isinstance(node, ml_collections.ConfigDict) else []
            raise SweepError(
                f"{prefix}unknown config field {key!r}"
                + (f"; {'.'.join(parents) or 'the config'} has {known}" if known else "")
            )
        if isinstance(value, list):
            value = tuple(value)  # JSON round trips turn tuples into lists
        old = node[leaf]
        if isinstance(old, tuple) and isinstance(value, list | tuple):
            value = tuple(value)
        try:
            node[leaf] = value
        except TypeError as e:
            raise SweepError(f"{prefix}config field {key!r}: {e}") from None
    return out


def jsonable(value: Any) -> Any:
    """Tuples → lists, recursively (what json writes); other values unchanged."""
    if isinstance(value, Mapping):
        return {k: jsonable(v) for k, v in value.items()}
    if isinstance(value, Sequence) and not isinstance(value, str):
        return [jsonable(v) for v in value]
    return value
