"""Session setup.

* MuJoCo picks its OpenGL backend when first imported, so choose the headless one (OSMesa)
  before any test module imports mujoco or dm_control.
* One persistent XLA compilation cache per test session, shared by the xdist workers and the
  ``experiments.train`` subprocesses (they inherit the environment): many tests compile the same
  debug-sized programs, and loading them is much cheaper than compiling them again
  (``tests/test_dreamer_loop.py`` alone: 181 s -> 135 s from a cold cache). It starts empty, so
  no result depends on an earlier session, and is removed at the end. A cache set by the caller
  (``JAX_COMPILATION_CACHE_DIR``) is used as it is and kept.
* XLA:CPU compiles at backend optimisation level 0 unless the caller's ``XLA_FLAGS`` names a
  level: the suite is mostly compilation of programs it then runs a few times (a debug
  ``experiments.train`` run: 93 s -> 68 s, the same losses), and what it checks is the math,
  not the code LLVM makes of it. The benchmarks compile at XLA's default.
* Modules are handed to the workers as pytest-xdist 3.9's ``loadscope`` orders them by default
  (most tests first). Collecting the slowest modules first has no effect under that reorder,
  and turning the reorder off (``--no-loadscope-reorder``) measured slower in a fresh-clone
  ``.ci/run``: 18 min 5 s against 17 min 12 s for the 1,261 tests.
"""

import os
import shutil
import tempfile

os.environ.setdefault("MUJOCO_GL", "osmesa")
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = " ".join(
        filter(None, [os.environ.get("XLA_FLAGS"), "--xla_backend_optimization_level=0"])
    )

#: The cache this process made, or None: in the xdist workers (they inherit the controller's
#: environment) and when the caller set one.
_OWN_CACHE = None
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:  # the controller (or a plain pytest run)
    _OWN_CACHE = os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(
        prefix="delayjax-test-xla-"
    )
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.1")


def pytest_sessionfinish(session):
    """The process that made the cache removes it."""
    if _OWN_CACHE is not None:
        shutil.rmtree(_OWN_CACHE, ignore_errors=True)
