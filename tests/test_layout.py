"""The package's shape, checked from its source: no import cycles (counting imports inside functions and under
TYPE_CHECKING), the layering of DESIGN.md, module size, and one name per concept."""

from __future__ import annotations

import ast
import collections
import os

import pytest

PKG = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "navimaster_jax")
MAX_LINES = 500

# Who may import whom (DESIGN.md "Layers"; the deliberate exceptions are WORKSPACE.md's): layer → layers it uses.
KERNELS = ("rewards", "advantages", "online_advantages", "objective", "text_match")
LAYERS = {
    "schema": (),
    "actions": (),
    **{k: ("actions", *KERNELS, "schema") for k in KERNELS},  # schema: the one finite-number check
    "models": (),
    "runtime": ("models",),  # the compiler-heap trim reuses models.host_memory.release_host_memory
    "envs": ("actions", "data.trajectory"),  # simulators emit Step / Trajectory directly
    "data": ("actions", "envs", "schema", "text_match"),
    "train": (
        "actions",
        *KERNELS,
        "models",
        "envs",
        "data",
        "schema",
        "runtime",
    ),  # runtime: distributed init
    "sft": ("actions", "models", "data", "schema", "train.state", "train.config", "train.checkpoint"),
    "eval": ("actions", *KERNELS, "models", "envs", "data", "schema", "train.checkpoint"),  # any checkpoint
    "workflows": ("actions", *KERNELS, "models", "envs", "data", "schema", "train", "sft", "eval", "runtime"),
}
# Public functions that several modules define on purpose: one protocol, one implementation per module.
SHARED_NAMES = {
    "build": "each GUI app module's screen builder (envs/gui/apps)",
    "convert_action": "each dataset loader's action conversion (data/loaders)",
    "split_episode_ids": "each dataset loader's split rule (data/loaders)",
    "default_config": "each config schema's ConfigDict of defaults (the trainer, workflow, collection, evaluation)",
    "validate": "each config schema's validator (the trainer, collection, evaluation)",
    "main": "each `python -m navimaster_jax....` entry point (the launcher, the sweep worker)",
}


def _modules() -> dict[str, str]:
    out = {}
    for dirpath, _, files in os.walk(PKG):
        for f in files:
            if f.endswith(".py"):
                path = os.path.join(dirpath, f)
                name = os.path.relpath(path, os.path.dirname(PKG))[:-3].replace(os.sep, ".")
                out[name.removesuffix(".__init__")] = path
    return out


MODULES = _modules()


def _imports(name: str, path: str) -> set[str]:
    """Every navimaster_jax module `name` imports, anywhere in the file (resolved to modules)."""
    tree = ast.parse(open(path).read(), path)
    is_pkg = path.endswith("__init__.py")
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = name.split(".")
                parts = parts if is_pkg else parts[:-1]
                parts = parts[: len(parts) - node.level + 1]
                base = ".".join(parts + ([base] if base else []))
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in MODULES else base for a in node.names]
        else:
            continue
        for t in targets:
            while t and t not in MODULES:
                t = t.rpartition(".")[0]
            if t and t.startswith("navimaster_jax") and t != name:
                out.add(t)
    return out


GRAPH = {name: _imports(name, path) for name, path in MODULES.items()}


def _layer(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def test_no_import_cycles():
    """Tarjan's strongly connected components over every import edge: none with more than one module."""
    index, low, stack, on, cycles = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in GRAPH[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for v in GRAPH:
        if v not in index:
            visit(v)
    assert not cycles, f"import cycles: {cycles}"


def test_the_walker_sees_function_level_imports(tmp_path):
    """The check above is only as good as the walker: a cycle hidden in a function body is found."""
    a = tmp_path / "a.py"
    a.write_text("def f():\n    from navimaster_jax.train import loop\n")
    assert "navimaster_jax.train.loop" in _imports("navimaster_jax.fake", str(a))


def _allowed(src: str, dst: str) -> bool:
    src_layer, dst_layer = _layer(src), _layer(dst)
    if src_layer == dst_layer or dst == "navimaster_jax" or src == "navimaster_jax":
        return True
    rules = LAYERS.get(src_layer)
    assert rules is not None, f"{src}: module outside every layer of LAYERS"
    target = dst.removeprefix("navimaster_jax.")
    return any(target == r or target.startswith(r + ".") for r in rules)


def test_layering():
    bad = sorted(f"{src} -> {dst}" for src, dsts in GRAPH.items() for dst in dsts if not _allowed(src, dst))
    assert not bad, "imports against DESIGN.md's layering:\n" + "\n".join(bad)


@pytest.mark.parametrize("name", sorted(MODULES))
def test_module_size(name):
    with open(MODULES[name]) as f:
        n = sum(1 for _ in f)
    assert n <= MAX_LINES, f"{name}: {n} lines > {MAX_LINES}"


def _public_definitions() -> tuple[dict[str, list[str]], dict[str, list[str]]]:
    classes, functions = collections.defaultdict(list), collections.defaultdict(list)
    for name, path in MODULES.items():
        for node in ast.parse(open(path).read(), path).body:
            if isinstance(node, ast.ClassDef) and not node.name.startswith("_"):
                classes[node.name].append(name)
            elif isinstance(node, ast.FunctionDef) and not node.name.startswith("_"):
                functions[node.name].append(name)
    return classes, functions


def test_one_name_per_concept():
    """No two public classes share a name; a public function name recurs only for one protocol."""
    classes, functions = _public_definitions()
    assert {k: v for k, v in classes.items() if len(v) > 1} == {}
    shared = {k: v for k, v in functions.items() if len(v) > 1 and k not in SHARED_NAMES}
    assert shared == {}


def test_the_suite_compiles_with_few_optimisations():
    """tests/conftest.py sets JAX_DISABLE_MOST_OPTIMIZATIONS before jax is imported; it must have taken."""
    from jax._src import compiler  # the flag is defined (and read from the environment) there

    assert compiler._DISABLE_MOST_OPTIMIZATIONS.value
