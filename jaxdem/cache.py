"""JAX's persistent compilation cache for jaxdem's runs.

Most of a short run's time is XLA compiling its programs (the chunk of steps, the
start, the last frame). JAX can keep compiled programs on disk, so that a later
process running the same programs (same scene structure, sizes, precision, device,
jax version) loads them instead of compiling them again.
:func:`use_compilation_cache` switches that on, once per process, at the start of
:func:`jaxdem.simulate` and :func:`jaxdem.sweep` (never on ``import jaxdem``), in
``$JAXDEM_CACHE_DIR/xla`` (default ``~/.cache/jaxdem/xla``, beside the native
kernels' build). ``JAXDEM_COMPILATION_CACHE=0`` or ``jaxdem run|sweep
--no-compilation-cache`` leaves it off. A cache folder configured in JAX already
(``JAX_COMPILATION_CACHE_DIR``, ``jax.config.update("jax_compilation_cache_dir",
...)``) is left as it is, with its settings.

The folder holds one file per program and is not trimmed: delete it to reclaim the
space. Like JAX's own cache it is trusted code: do not share it with users you do
not trust.
"""
from __future__ import annotations

import os
import warnings
from pathlib import Path

#: values of ``$JAXDEM_COMPILATION_CACHE`` that switch the cache off
OFF = ("0", "false", "no", "off")

#: programs that compile faster than this are not written (JAX's default is 1 s,
#: which keeps only the few large programs of a run; the small ones, a couple of
#: hundred per run, then compile again in every process)
MIN_COMPILE_TIME = 0.0

_decided = False
_path: Path | None = None


def cache_dir() -> Path:
    """The folder jaxdem gives JAX's compilation cache: ``<native cache>/xla``."""
    from .native import _cache_dir
    return _cache_dir() / "xla"


def use_compilation_cache(enabled: bool | None = None) -> Path | None:
    """Switch on JAX's persistent compilation cache for this process; the first
    call decides and later calls return its answer: the folder in use, or None when
    the cache is off. ``enabled=None`` follows ``$JAXDEM_COMPILATION_CACHE`` (on
    unless ``0``, ``false``, ``no`` or ``off``); ``False`` leaves it off (the CLI's
    ``--no-compilation-cache``). A folder already configured in JAX is kept and
    returned, whatever ``enabled`` says."""
    global _decided, _path
    if _decided:
        return _path
    _decided = True
    if enabled is None:
        enabled = os.environ.get("JAXDEM_COMPILATION_CACHE", "1").strip().lower() not in OFF
    import jax
    configured = jax.config.jax_compilation_cache_dir
    if configured:
        _path = Path(configured) if jax.config.jax_enable_compilation_cache else None
        return _path
    if not enabled or not jax.config.jax_enable_compilation_cache:
        return None
    path = cache_dir()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:   # else JAX warns on every compile
        warnings.warn(f"jaxdem: no compilation cache ({path}: {e.strerror or e})", RuntimeWarning)
        return None
    jax.config.update("jax_compilation_cache_dir", str(path))
    if ("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ
            and jax.config.jax_persistent_cache_min_compile_time_secs == 1.0):   # JAX's default
        jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_TIME)
    _path = path
    return path
