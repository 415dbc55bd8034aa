"""Fixtures shared by several test modules."""

from __future__ import annotations

import jax
import pytest


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    """A persistent XLA compilation cache for one module (its runs share compiled executables); the
    previous settings are restored afterwards. Subprocesses get it through JAX_COMPILATION_CACHE_DIR."""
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
