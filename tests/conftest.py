import os
from pathlib import Path

os.environ.setdefault("MPLBACKEND", "Agg")
# Many tests compile the same step graph (same scene, same sizes) from fresh closures, and most of a
# small test's time is XLA compiling it. JAX's persistent compilation cache, keyed by the optimised
# graph, the compile options and the JAX version, hands a compiled executable to every later test,
# xdist worker and subprocess that builds the same graph; it changes no result. A cold cache is
# filled in the first run (CI's clean checkout); later local runs start warm. Set
# JAX_COMPILATION_CACHE_DIR to move it, or to an empty string to switch it off.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR",
                      str(Path(__file__).resolve().parents[1] / ".pytest_cache" / "jax-compilation"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")

import jax
import numpy as np
import pytest


@pytest.fixture
def x64():
    """Runs a test in float64 without flipping the global flag for the rest of the session."""
    with jax.enable_x64(True):
        yield


def tolerance(dtype):
    return {np.dtype("float32"): 1e-4, np.dtype("float64"): 1e-10}[np.dtype(dtype)]


def pytest_collection_modifyitems(config, items):
    """Keeps the tests that share a module-scoped fixture of their own module on one xdist worker.

    The test command distributes with ``--dist loadgroup``: tests without a group go to whichever
    worker is free, and each group goes to one worker. Without the groups, a module fixture (three
    still-water runs, a settled heap) is computed once on every worker that runs one of its tests:
    the still-water runs took 96 s and again 92 s in one suite run.
    """
    for item in items:
        info = getattr(item, "_fixtureinfo", None)
        if info is None:
            continue
        module = item.nodeid.split("::")[0]
        shares = any(defs and defs[-1].scope != "function" and defs[-1].baseid == module
                     for defs in info.name2fixturedefs.values())
        if shares:
            item.add_marker(pytest.mark.xdist_group(module))
