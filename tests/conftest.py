"""Test-run settings.

Every test compiles afresh: the command line's on-disk compilation cache is off for the
tests that call it in this process (tests/test_compile_apart.py counts compiles).

After each test module JAX's in-memory caches are cleared: every compiled XLA CPU program
holds its own memory mappings, and the default run compiles thousands of programs, which
would otherwise approach the kernel's per-process limit on mappings (``vm.max_map_count``,
65530 by default), where compilation fails.
"""
import gc
import os

import jax
import pytest

os.environ["JAXPPG_CACHE_DIR"] = ""


@pytest.fixture(autouse=True, scope="module")
def _fresh_jax_caches():
    yield
    jax.clear_caches()
    gc.collect()
