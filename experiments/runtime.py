"""The process settings of ``experiments.train``: quiet logs and the compilation cache.

``quiet_logs`` must run before JAX is imported (XLA reads its log level once, when its C++
runtime loads). ``compilation_cache`` turns on JAX's persistent cache, so a rerun or a resume
loads its compiled programs from disk instead of compiling them again. ``CompileClock`` sums the
seconds JAX spends tracing, lowering and compiling (a cache hit counts only its load), from
JAX's own monitoring events. ``cpu_name`` names the processor for result files.
"""

from __future__ import annotations

import logging
import os
import pathlib
import platform
import subprocess
import sys
import threading

#: JAX's monitoring events of one compilation: tracing, lowering, backend compile (or load).
COMPILE_EVENTS = (
    "/jax/core/compile/jaxpr_trace_duration",
    "/jax/core/compile/jaxpr_to_mlir_module_duration",
    "/jax/core/compile/backend_compile_duration",
)


def cpu_name() -> str:
    """The processor's model name (``/proc/cpuinfo``), else what ``platform`` knows."""
    try:
        with open("/proc/cpuinfo") as f:
            return next(line.split(":", 1)[1].strip() for line in f if "model name" in line)
    except (OSError, StopIteration):
        return platform.processor() or platform.machine()


def machine() -> str:
    """The CPU model, its core count and the JAX version, in words."""
    import jax

    return (f"{cpu_name()}, {os.cpu_count()} cores visible, JAX {jax.__version__} on "
            f"{jax.devices()[0]}")  # fmt: skip


def commit() -> str:
    """The short hash of HEAD, marked where ``delayjax/`` or ``experiments/`` has uncommitted
    changes; ``unknown`` without git."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True
        )
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "delayjax", "experiments"],
                               capture_output=True, text=True)  # fmt: skip
    except OSError:
        return "unknown"
    return out.stdout.strip() + (" (with uncommitted changes)" if dirty.stdout.strip() else "")


def quiet_logs(verbose: bool) -> None:
    """Unless ``verbose``: XLA's C++ log at FATAL only (its "slow compile" alarms and their
    advice to file a bug are part of normal CPU runs here), and JAX's, orbax's and absl's
    Python loggers at ERROR, and asyncio's leftovers of a failed checkpoint read dropped. A
    level the user set (``TF_CPP_MIN_LOG_LEVEL``) is kept."""
    if verbose:
        return
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    for name in ("jax", "absl", "orbax", "orbax.checkpoint"):
        logging.getLogger(name).setLevel(logging.ERROR)
    # A checkpoint that fails to read leaves orbax's other pending reads behind: asyncio then
    # logs "Task exception was never retrieved" with their tracebacks, and TensorStore's
    # callbacks, finishing after orbax closed its event loop, raise "Event loop is closed" into
    # sys.unraisablehook. The one-line DamagedCheckpointError already says what failed.
    logging.getLogger("asyncio").setLevel(logging.CRITICAL)
    sys.unraisablehook = _drop_closed_loop(sys.unraisablehook)


def _drop_closed_loop(hook):
    def unraisable(info) -> None:
        if isinstance(info.exc_value, RuntimeError) and "Event loop is closed" in str(
            info.exc_value
        ):
            return
        hook(info)

    unraisable.drops_closed_loop = True
    return hook if getattr(hook, "drops_closed_loop", False) else unraisable


def cache_dir(flag: str | None, environ: dict | None = None) -> pathlib.Path | None:
    """The compilation cache directory of ``--compilation-cache`` (``None`` for ``off``):
    the flag's directory, else ``$JAX_COMPILATION_CACHE_DIR``, else the per-user
    ``$XDG_CACHE_HOME/delayjax/xla`` (``~/.cache/delayjax/xla``)."""
    env = os.environ if environ is None else environ
    if flag is not None:
        return None if flag == "off" else pathlib.Path(flag).expanduser()
    if env.get("JAX_COMPILATION_CACHE_DIR"):
        return pathlib.Path(env["JAX_COMPILATION_CACHE_DIR"])
    root = env.get("XDG_CACHE_HOME") or pathlib.Path.home() / ".cache"
    return pathlib.Path(root) / "delayjax" / "xla"


def compilation_cache(directory: pathlib.Path | None) -> None:
    """Points JAX's persistent compilation cache at ``directory`` (created; ``None``: off).
    Programs that compile in under a second are not stored (JAX's default threshold)."""
    import jax

    if directory is None:
        jax.config.update("jax_enable_compilation_cache", False)
        return
    directory.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(directory))
    jax.config.update("jax_enable_compilation_cache", True)


class CompileClock:
    """Seconds of compilation seen since :meth:`install` (``total``), from every thread."""

    def __init__(self) -> None:
        self.total = 0.0
        self._lock = threading.Lock()

    def _listen(self, event: str, duration: float, **_: object) -> None:
        if event in COMPILE_EVENTS:
            with self._lock:
                self.total += duration

    def install(self) -> CompileClock:
        import jax

        jax.monitoring.register_event_duration_secs_listener(self._listen)
        return self

    def remove(self) -> None:
        import jax

        jax.monitoring.unregister_event_duration_listener(self._listen)
