"""Config schemas: typed keyword-only dataclasses are the one source of truth for every config tree.

A schema is a dataclass whose fields carry types and defaults and whose docstring documents each field
under ``Attributes:`` (one line per field at least); nested dataclasses are blocks. From it:

* :func:`to_config_dict` builds the ml_collections ConfigDict that config files start from and flags
  override (``--config.reward.theta_d=100``). Optional fields are typed placeholders, so a flag can set a
  field whose default is None.
* :func:`from_config` turns a ConfigDict (or mapping) back into the validated, frozen dataclass: every key
  is checked against the schema (an unknown key anywhere fails with its dotted path and the nearest valid
  name), every value against its type, then each block's own ``__post_init__`` checks run; their errors are
  re-raised with the dotted path (``config.rollout.group_size must be …``).
* :func:`apply_arg` reads a config file's argument string: a bare word picks a preset and ``key=value``
  pairs set named knobs or any dotted field, typed by the schema
  (``--config=configs/standin.py:quick,reward=sparse,reward.theta_h=None``).

Supported field types: bool, int, float, str, ``X | None``, ``tuple[X, ...]``, ``tuple[X, Y]``,
``dict[str, X]``, ``Any``, ``Literal``-free strings checked by the block, and nested schema dataclasses.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import math
import numbers
import re
import types
import typing
from collections.abc import Callable, Mapping
from typing import Any

import ml_collections
from ml_collections import config_dict

__all__ = [
    "ConfigError",
    "apply_arg",
    "block",
    "field_docs",
    "from_config",
    "is_finite_number",
    "split_arg",
    "to_config_dict",
    "to_dict",
]


class ConfigError(ValueError):
    """A config key or value that the schema refuses; the message names the dotted field."""


def is_finite_number(value: object) -> bool:
    """A real number (not a bool) that is finite: the one check every config block's validation uses."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)


def block(cls: type, **overrides: Any) -> Any:
    """A nested block field: the block's defaults, with `overrides` (e.g. block(ObjectiveConfig, kl_clamp=10.0))."""
    return dataclasses.field(default_factory=functools.partial(cls, **overrides))


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """Field name → its doc, read from the ``Attributes:`` sections of the class's docstring and its bases'
    (Google style; a subclass documents the fields it adds or redefines). A block whose fields mirror
    another class's names that class in `FIELD_DOCS_FROM` instead of repeating its docs."""
    out: dict[str, str] = {}
    for base in reversed(cls.__mro__[1:]):
        if dataclasses.is_dataclass(base):
            out.update(field_docs(base))
    for source in getattr(cls, "FIELD_DOCS_FROM", ()):  # a block mirroring another class's fields
        out.update(field_docs(source))
    out.update(_own_docs(cls.__doc__ or ""))
    return out


def _own_docs(doc: str) -> dict[str, str]:
    out: dict[str, str] = {}
    lines = doc.splitlines()
    try:
        start = next(i for i, line in enumerate(lines) if line.strip() == "Attributes:")
    except StopIteration:
        return out
    indent = None
    current = None
    for line in lines[start + 1 :]:
        if not line.strip():
            continue
        width = len(line) - len(line.lstrip())
        if indent is None:
            indent = width
        if width < indent:
            break
        m = re.match(r"\s*([A-Za-z_][A-Za-z0-9_]*(?:\s*,\s*[A-Za-z_][A-Za-z0-9_]*)*)\s*:\s*(.*)", line)
        if width == indent and m:
            names = [n.strip() for n in m.group(1).split(",")]
            for n in names:
                out[n] = m.group(2).strip()
            current = names
        elif current:
            for n in current:
                out[n] = (out[n] + " " + line.strip()).strip()
    return out


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _is_schema(tp: Any) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _optional(tp: Any) -> tuple[bool, Any]:
    """(is X | None, X)."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(tp)) == 2:
            return True, args[0]
    return False, tp


def _scalar_type(tp: Any) -> type | None:
    """The Python type of a placeholder for fields whose default is None."""
    _, inner = _optional(tp)
    if inner in (bool, int, float, str):
        return inner
    if typing.get_origin(inner) is tuple:
        return tuple
    return None


# ---- schema -> ConfigDict ------------------------------------------------------------------------------


def to_config_dict(obj: Any) -> ml_collections.ConfigDict:
    """The ConfigDict of a schema instance (its current values), blocks as nested ConfigDicts."""
    if not dataclasses.is_dataclass(obj) or isinstance(obj, type):
        raise TypeError(f"to_config_dict needs a dataclass instance, got {obj!r}")
    c = ml_collections.ConfigDict()
    hints = _hints(type(obj))
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if dataclasses.is_dataclass(v):
            c[f.name] = to_config_dict(v)
        elif v is None:
            kind = _scalar_type(hints[f.name])
            c[f.name] = config_dict.placeholder(kind) if kind is not None else None
        elif isinstance(v, Mapping):
            c[f.name] = ml_collections.ConfigDict(dict(v))
        else:
            c[f.name] = v
    return c


def to_dict(obj: Any) -> dict[str, Any]:
    """A schema instance as plain JSON-able data (tuples become lists), for config.json."""

    def conv(v: Any) -> Any:
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, Mapping):
            return {str(k): conv(x) for k, x in v.items()}
        if isinstance(v, list | tuple):
            return [conv(x) for x in v]
        return v

    return conv(obj)


# ---- ConfigDict -> schema ------------------------------------------------------------------------------


def _plain(config: Any) -> Any:
    if isinstance(config, ml_collections.ConfigDict | config_dict.FrozenConfigDict):
        return config.to_dict()
    if isinstance(config, config_dict.FieldReference):
        return config.get()
    return config


def _fail(path: str, rule: str, value: Any) -> ConfigError:
    return ConfigError(f"{path} must be {rule}, got {value!r}")


def unknown_key_error(path: str, key: str, known: list[str]) -> ConfigError:
    """The error for an unknown key: dotted path, the nearest valid name, the valid names."""
    close = difflib.get_close_matches(key, known, n=1, cutoff=0.6)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    where = path.rpartition(".")[0] or "config"
    return ConfigError(f"{path}: unknown field{hint} ({where} has: {', '.join(sorted(known))})")


def _convert(value: Any, tp: Any, path: str) -> Any:
    value = _plain(value)
    optional, inner = _optional(tp)
    if value is None:
        if optional or tp is Any:
            return None
        raise _fail(path, f"a {_type_name(tp)} (not None)", value)
    tp = inner
    if tp is Any:
        return value
    if _is_schema(tp):
        return from_config(tp, value, path=path)
    origin = typing.get_origin(tp)
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise _fail(path, "True or False", value)
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return int(value)
        if isinstance(value, float) and value.is_integer():
            return int(value)
        raise _fail(path, "an integer", value)
    if tp is float:
        if isinstance(value, int | float) and not isinstance(value, bool):
            return float(value)
        raise _fail(path, "a number", value)
    if tp is str:
        if isinstance(value, str):
            return value
        raise _fail(path, "a string", value)
    if origin is tuple:
        args = typing.get_args(tp)
        if isinstance(value, str):
            value = [v.strip() for v in value.split(",") if v.strip()]
        if not isinstance(value, list | tuple):
            raise _fail(path, "a list", value)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], f"{path}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise _fail(path, f"a list of {len(args)} values", value)
        return tuple(_convert(v, a, f"{path}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if origin in (dict, Mapping, typing.Mapping) or tp is dict:
        args = typing.get_args(tp)
        if not isinstance(value, Mapping):
            raise _fail(path, "a mapping", value)
        vt = args[1] if args else Any
        return {str(k): _convert(v, vt, f"{path}.{k}") for k, v in value.items()}
    raise TypeError(f"{path}: schema type {tp!r} is not supported")


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def from_config(cls: type, config: Any, *, path: str = "config") -> Any:
    """The validated schema instance of `config` (a ConfigDict or mapping); see the module docstring.

    Raises:
      ConfigError (a ValueError): naming the dotted field of the first problem.
    """
    values = _plain(config)
    if not isinstance(values, Mapping):
        raise _fail(path, f"a block of {cls.__name__} fields", values)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    for key in values:
        if key not in fields:
            raise unknown_key_error(f"{path}.{key}", str(key), list(fields))
    hints = _hints(cls)
    kwargs = {
        name: _convert(values[name], hints[name], f"{path}.{name}") for name in fields if name in values
    }
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (ValueError, TypeError) as e:
        raise ConfigError(_with_path(str(e), cls, path, fields)) from None


def _with_path(msg: str, cls: type, path: str, fields: Mapping[str, Any]) -> str:
    """A block's own validation message with the block's dotted path in front of the field it names."""
    if msg.startswith("config."):  # already a full dotted path
        return msg
    if msg.startswith(f"{cls.__name__}."):  # "RewardConfig.theta_h must be …"
        return f"{path}.{msg[len(cls.__name__) + 1 :]}"
    head = re.split(r"[\s\[=]", msg, maxsplit=1)[0]
    if head.split(".")[0] in fields:  # "group_size must be …", "lora.rank is …" (a nested block's field)
        return f"{path}.{msg}"
    return f"{path}: {msg}"


# ---- config-file arguments -----------------------------------------------------------------------------


def split_arg(arg: str, presets: tuple[str, ...], where: str) -> tuple[str, dict[str, str]]:
    """("preset", {"key": "value", ...}) of an argument like ``quick,reward=sparse,seed=3``.

    Commas inside brackets belong to the value: ``data.prompt_buckets=(256,384)`` is one pair.

    Raises:
      ConfigError: an unknown preset (with a suggestion), a repeated key or a second preset.
    """
    preset, pairs = "", {}
    for token in (t.strip() for t in _top_level_split(arg or "")):
        if not token:
            continue
        if "=" in token:
            key, _, value = token.partition("=")
            key = key.strip()
            if key in pairs:
                raise ConfigError(f"{where}: {key!r} given twice in the config argument {arg!r}")
            pairs[key] = value.strip()
        elif token in presets and not preset:
            preset = token
        else:
            close = difflib.get_close_matches(token, [p for p in presets if p], n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise ConfigError(
                f"{where}: unknown config argument {token!r}{hint} (presets: "
                f"{[p for p in presets if p]}; or key=value pairs)"
            )
    return preset, pairs


def _top_level_split(text: str) -> list[str]:
    """`text` split at the commas outside (), [] and {}."""
    parts, depth, start = [], 0, 0
    for i, ch in enumerate(text):
        depth += ch in "([{"
        depth -= ch in ")]}"
        if ch == "," and depth <= 0:
            parts.append(text[start:i])
            start = i + 1
    return [*parts, text[start:]]


def parse_value(text: str, tp: Any, path: str) -> Any:
    """A typed value from its text in a config argument ("None", "true", "1e-5", "dense", "1;2;3", or a
    bracketed tuple "(256,384)")."""
    optional, inner = _optional(tp)
    if text.lower() == "none":
        if optional:
            return None
        raise _fail(path, f"a {_type_name(inner)} (not None)", text)
    if inner is bool:
        if text.lower() in ("true", "false"):
            return text.lower() == "true"
        raise _fail(path, "true or false", text)
    if inner is int:
        try:
            return int(text)
        except ValueError:
            raise _fail(path, "an integer", text) from None
    if inner is float:
        try:
            v = float(text)
        except ValueError:
            raise _fail(path, "a number", text) from None
        if not math.isfinite(v):
            raise _fail(path, "a finite number", text)
        return v
    if typing.get_origin(inner) is tuple:
        args = typing.get_args(inner)
        bracketed = len(text) >= 2 and text[0] + text[-1] in ("()", "[]")
        parts = [p.strip() for p in (_top_level_split(text[1:-1]) if bracketed else text.split(";"))]
        parts = [p for p in parts if p]
        elem = [args[0]] * len(parts) if len(args) == 2 and args[1] is Ellipsis else list(args)
        if len(elem) != len(parts):
            raise _fail(path, f"{len(elem)} values separated by ';'", text)
        return tuple(parse_value(p, t, f"{path}[{i}]") for i, (p, t) in enumerate(zip(parts, elem)))
    return text


def _field_type(cls: type, dotted: str, where: str) -> Any:
    """The type of a dotted field (a key of a dict-typed field takes the dict's value type)."""
    node, path = cls, "config"
    parts = dotted.split(".")
    for i, part in enumerate(parts):
        path = f"{path}.{part}"
        if typing.get_origin(node) in (dict, Mapping, typing.Mapping):
            tp = typing.get_args(node)[1] if typing.get_args(node) else Any
        else:
            names = [f.name for f in dataclasses.fields(node)]
            if part not in names:
                raise unknown_key_error(path, part, names)
            tp = _optional(_hints(node)[part])[1]
        if i == len(parts) - 1:
            return tp if typing.get_origin(node) in (dict, Mapping, typing.Mapping) else _hints(node)[part]
        if not (_is_schema(tp) or typing.get_origin(tp) in (dict, Mapping, typing.Mapping)):
            raise ConfigError(f"{where}: {path} is not a block")
        node = tp
    raise AssertionError("unreachable")


def apply_arg(
    config: ml_collections.ConfigDict,
    pairs: Mapping[str, str],
    schema: type,
    *,
    knobs: Mapping[str, Callable[[ml_collections.ConfigDict, str], None]] | None = None,
    where: str = "config",
) -> ml_collections.ConfigDict:
    """Applies ``key=value`` pairs of a config argument: a knob of the config file, else a dotted field.

    Args:
      config: the ConfigDict built from `schema` (modified in place and returned).
      pairs: from split_arg.
      schema: the schema class the config is built from (types every dotted field).
      knobs: name → fn(config, value) for the file's own shortcuts (e.g. "reward": sets several fields).
      where: names the config file in errors.
    """
    knobs = dict(knobs or {})
    for key, text in pairs.items():
        if key in knobs:
            knobs[key](config, text)
            continue
        try:
            tp = _field_type(schema, key, where)
        except ConfigError as e:
            if "." not in key and knobs:
                close = difflib.get_close_matches(key, list(knobs), n=1)
                hint = f"; did you mean {close[0]!r}?" if close else ""
                raise ConfigError(
                    f"{where}: {key!r} is neither a knob{hint} (knobs: {sorted(knobs)}) nor a "
                    f"config field ({e})"
                ) from None
            raise ConfigError(f"{where}: {e}") from None
        value = parse_value(text, tp, f"config.{key}")
        *parents, leaf = key.split(".")
        node = config
        for p in parents:
            node = node[p]
        node[leaf] = value
    return config
