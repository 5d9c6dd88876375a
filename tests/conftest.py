"""Every test compiles afresh: the command line's on-disk compilation cache is off for the
tests that call it in this process (tests/test_compile_apart.py counts compiles)."""
import os

os.environ["JAXPPG_CACHE_DIR"] = ""
