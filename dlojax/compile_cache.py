"""Compiled code kept between processes: JAX's persistent compilation cache, set up once.

dlojax compiles its estimator for each shape of batch it meets (tens of seconds on a CPU
for the labeling walk). JAX can keep compiled programs on disk and load them in a later
process; :func:`use_compile_cache` points it at a directory of dlojax's own, so that a
script, a notebook or the ``dlojax`` command run again on recordings of the same shape
compiles nothing::

    import dlojax
    dlojax.use_compile_cache()          # ~/.cache/dlojax/jit, or $DLOJAX_COMPILE_CACHE

The command line calls it itself. The cache may be deleted at any time; it holds some
megabytes for each shape of recording seen.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["CACHE_ENV", "compile_cache_dir", "use_compile_cache"]

CACHE_ENV = "DLOJAX_COMPILE_CACHE"
"""Environment variable: a directory for dlojax's compilation cache, or ``off``."""

_OFF = ("", "0", "off", "no", "false")


def compile_cache_dir(environ=None) -> Path | None:
    """Where dlojax keeps compiled code between runs, or None for no cache of its own.

    ``DLOJAX_COMPILE_CACHE``: a directory, or ``off`` (also ``0``, ``no``, ``false`` or
    empty); unset, ``$XDG_CACHE_HOME/dlojax/jit`` (``~/.cache/dlojax/jit`` without
    XDG_CACHE_HOME). Where ``JAX_COMPILATION_CACHE_DIR`` is set, JAX uses that cache and
    dlojax adds none. ``environ``: a mapping in place of ``os.environ``.
    """
    env = os.environ if environ is None else environ
    if env.get("JAX_COMPILATION_CACHE_DIR"):
        return None
    own = env.get(CACHE_ENV)
    if own is not None:
        if own.strip().lower() in _OFF:
            return None
        return Path(own).expanduser()
    base = env.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "dlojax" / "jit"


def use_compile_cache(path=None) -> Path | None:
    """Points JAX's persistent compilation cache at ``path`` (default
    :func:`compile_cache_dir`) and caches every compiled program, however quick to compile.

    Call it before the first estimate of the process. Where a cache is already set up
    (``JAX_COMPILATION_CACHE_DIR``, or ``jax_compilation_cache_dir`` set by your code),
    that one is kept. A directory that cannot be made or written to means no cache (every
    run compiles afresh), not an error.

    Returns:
        The directory in use, or None where dlojax set up none.
    """
    where = compile_cache_dir() if path is None else Path(path).expanduser()
    if where is None:
        return None
    import jax  # here: `dlojax --help` and a bad argument answer without JAX

    if jax.config.jax_compilation_cache_dir:  # the caller's own cache
        return Path(jax.config.jax_compilation_cache_dir)
    try:
        where.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    if not os.access(where, os.W_OK):
        return None
    jax.config.update("jax_compilation_cache_dir", str(where))
    # JAX keeps only programs that took a second or more to compile; dlojax's small ones
    # (reconstruction, the doubt checks) add up to seconds a run, so every one is kept.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    return where
