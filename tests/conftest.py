"""Fixtures shared by several test modules, and the suite's compile setting and xdist grouping."""

from __future__ import annotations

import os

import pytest

# Tests compile hundreds of tiny programs and run each a few times, so compilation is most of their time: ask
# XLA for less optimisation work (LLVM at -O0, no expensive passes). The semantics do not change, and the
# bit-exactness tests compare two programs built under the same setting. Measured on the 2-core VM: the fast
# suite's compile-bound files take a third less time. Set in the environment before anything imports jax
# (jax reads it then), so subprocesses that the tests start inherit it; jax itself is not imported here, so
# the xdist controller, which runs no test, starts without it.
os.environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    """A persistent XLA compilation cache for one module (its runs share compiled executables); the
    previous settings are restored afterwards. Subprocesses get it through JAX_COMPILATION_CACHE_DIR."""
    import jax
    from jax._src import compilation_cache as cc

    from navimaster_jax.runtime import enable_compile_cache

    d = str(tmp_path_factory.mktemp("jaxcache"))
    old = (
        jax.config.jax_compilation_cache_dir,
        jax.config.jax_persistent_cache_min_compile_time_secs,
        jax.config.jax_persistent_cache_min_entry_size_bytes,
    )
    enable_compile_cache(d)
    cc.reset_cache()
    yield d
    jax.config.update("jax_compilation_cache_dir", old[0])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", old[1])
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", old[2])
    cc.reset_cache()


# Modules that run transformers' PyTorch model or processor as the oracle. Importing torch and transformers'
# modelling code takes several seconds per process, so `--dist loadgroup` (Makefile) sends these modules to one
# pytest-xdist worker; every other module is a group of its own (a module's fixtures are built once, as with
# --dist loadfile).
TORCH_ORACLE_MODULES = frozenset(
    {"test_loading", "test_model_parity", "test_positions", "test_processor", "test_sampling", "test_standin"}
)


def pytest_collection_modifyitems(config, items):
    for item in items:
        stem = item.path.stem
        item.add_marker(pytest.mark.xdist_group("torch-oracle" if stem in TORCH_ORACLE_MODULES else stem))
