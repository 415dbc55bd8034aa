"""Fixtures shared by several test modules, and the suite's compile setting and xdist grouping."""

from __future__ import annotations

import os
import shutil
import tempfile

import pytest

# Tests compile hundreds of tiny programs and run each a few times, so compilation is most of their time: ask
# XLA for less optimisation work (LLVM at -O0, no expensive passes). The semantics do not change, and the
# bit-exactness tests compare two programs built under the same setting. Measured on the 2-core VM: the fast
# suite's compile-bound files take a third less time. Set in the environment before anything imports jax
# (jax reads it then), so subprocesses that the tests start inherit it; jax itself is not imported here, so
# the xdist controller, which runs no test, starts without it.
os.environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")

# One persistent XLA compilation cache for the whole session: the xdist controller makes the directory before
# it starts the workers, which (and every subprocess a test starts) inherit it through the environment, so a
# program that several modules compile (the tiny model's sampler, scorer and update at the same shapes) is
# compiled once per session instead of once per module. The cache is keyed by the HLO, the compile options
# and the devices, so a hit runs the same executable a fresh compile would. The controller deletes
# the directory at the end.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="navimaster_jax_cache_")
    os.environ["NAVIMASTER_TEST_OWNS_JAX_CACHE"] = str(os.getpid())
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")


def pytest_unconfigure(config):
    if os.environ.get("NAVIMASTER_TEST_OWNS_JAX_CACHE") == str(os.getpid()):
        shutil.rmtree(os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)


@pytest.fixture
def xla_optimized():
    """XLA's full optimisation for one test whose time is the model's execution (a training loop of a hundred
    steps), not its compiles: the suite's default (above) runs such a loop at about half the speed (measured on
    the 2-core VM: the tiny base pretraining step 0.8 s at -O0, 0.42 s optimised, each compile ≈10 s either
    way)."""
    import jax

    old = jax.config.values["jax_disable_most_optimizations"]
    jax.config.update("jax_disable_most_optimizations", False)
    yield
    jax.config.update("jax_disable_most_optimizations", old)


# Modules that run transformers' PyTorch model or processor as the oracle. Importing torch and transformers'
# modelling code takes several seconds per process, so `--dist loadgroup` (Makefile) sends these modules to one
# pytest-xdist worker; every other module is a group of its own (a module's fixtures are built once, as with
# --dist loadfile).
TORCH_ORACLE_MODULES = frozenset(
    {"test_loading", "test_model_parity", "test_positions", "test_processor", "test_sampling", "test_standin"}
)


# The longest groups, longest first (seconds in the whole suite on the 2-core VM, 2026-12-25: 202, 137, ≈130
# for the torch-oracle modules, then 74 … 42). Workers take groups in collection order, so these start first
# and the short modules fill in behind them; in pytest-xdist's default order (groups with the most tests
# first) the multi-process and base-pretraining modules, which have few tests, came last and the suite ended
# on one busy worker beside an idle one.
LONGEST_FIRST = (
    "test_multiprocess",
    "test_base",
    "torch-oracle",
    "test_lora",
    "test_train_e2e",
    "test_sweeps",
    "test_train_sharding",
    "test_multiprocess_online",
    "test_pipeline",
    "test_sft",
    "test_dynamic_sampling",
    "test_scoring",
    "test_online_train",
)


def _group(item) -> str:
    stem = item.path.stem
    return "torch-oracle" if stem in TORCH_ORACLE_MODULES else stem


def pytest_configure(config):
    if hasattr(config.option, "loadscopereorder"):  # pytest-xdist: keep the collection order below
        config.option.loadscopereorder = False


def pytest_collection_modifyitems(config, items):
    for item in items:
        item.add_marker(pytest.mark.xdist_group(_group(item)))
    rank = {g: i for i, g in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(_group(item), len(rank)))  # stable: the rest keep their order
