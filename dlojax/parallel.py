"""A batch of frames split over the CPU's cores by threads, on one device.

The path :func:`dlojax.sharding.map_frames` takes where JAX has one device: a library
user's process, in which JAX makes one CPU device of all the cores unless asked otherwise
before it starts (the command line asks for one a core and shards instead).

XLA on CPU runs a compiled loop (the labeling walk: ``lax.map`` over frames, ``lax.scan``
over steps) on one core: its iterations are sequential and each is too small to be split
further. Frames are independent, so a batch can be cut into one slice per core and the
slices run from Python threads at the same time (JAX releases the GIL while a computation
runs). Every slice has the same shape (the last is padded by repeating its final frame and
the padding dropped), so all of them share one compiled executable, and the result of a
frame does not depend on how the batch was cut.

Only concrete arrays can be cut this way: under a caller's ``jit`` or ``vmap`` the inputs
are tracers and the function is called whole; so is a call made from inside a slice
(``estimate`` cuts its batch, and the ``label`` it calls must not cut it again).
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import jax
import jax.numpy as jnp

__all__ = ["env_count", "workers", "map_slices", "concrete", "inside_slice", "MIN_SLICE"]

MIN_SLICE = 64
"""Fewest frames per slice: below it a batch runs whole (a call costs ~0.1 ms to dispatch,
tens of frames of labeling)."""

_POOL: dict[int, ThreadPoolExecutor] = {}
_INSIDE = threading.local()


def env_count(name: str, minimum: int = 1) -> int | None:
    """The integer of at least ``minimum`` the environment variable ``name`` holds, None
    where it is unset or empty; a ValueError naming it for anything else."""
    env = os.environ.get(name, "").strip()
    if not env:
        return None
    try:
        n = int(env)
    except ValueError:
        n = minimum - 1
    if n < minimum:
        what = "a positive integer" if minimum == 1 else f"an integer of at least {minimum}"
        raise ValueError(f"{name} must be {what}, got {env!r}")
    return n


def workers() -> int:
    """Number of slices to cut a batch into: the environment variable ``DLOJAX_THREADS``
    if set, else the cores this process may run on."""
    w = env_count("DLOJAX_THREADS")
    if w is not None:
        return w
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on every platform
        return os.cpu_count() or 1


def concrete(x) -> bool:
    """Whether ``x`` is a value, not a tracer of an enclosing jit, vmap or grad."""
    return not isinstance(x, jax.core.Tracer)


def inside_slice() -> bool:
    """Whether this thread is running a slice of :func:`map_slices` (whose batch is not
    to be cut again)."""
    return getattr(_INSIDE, "flag", False)


def map_slices(fn: Callable[..., Any], *args, n_workers: int | None = None,
               min_slice: int = MIN_SLICE):
    """``fn(*args)`` for arrays ``args`` sharing a leading batch axis B, over the cores.

    Args:
        fn: maps arrays with leading axis b to a pytree of arrays with leading axis b,
            frame by frame (frame i of the output depends on frame i of the inputs only).
        *args: arrays (B, ...), or None (passed on as it is).
        n_workers: slices (default :func:`workers`).
        min_slice: fewest frames per slice; smaller batches are not cut.

    Returns:
        The pytree ``fn(*args)`` would return, as jax arrays.
    """
    arrays = [a for a in args if a is not None]
    b = arrays[0].shape[0]
    if b < 2 * max(int(min_slice), 1):  # too short to cut (a single frame: its latency)
        return fn(*args)
    w = workers() if n_workers is None else int(n_workers)
    w = min(w, b // max(int(min_slice), 1))
    if w < 2 or inside_slice() or not all(map(concrete, arrays)):
        return fn(*args)
    size = -(-b // w)
    pad = size * w - b

    def piece(i):
        lo = i * size
        parts = []
        for a in args:
            if a is not None:
                a = a[lo:lo + size]
                if a.shape[0] < size:  # the last slice: repeat its final frame
                    a = jnp.concatenate([a, jnp.repeat(a[-1:], size - a.shape[0], 0)])
            parts.append(a)
        _INSIDE.flag = True
        try:
            return jax.block_until_ready(fn(*parts))
        finally:
            _INSIDE.flag = False

    pool = _POOL.get(w)
    if pool is None:
        pool = _POOL[w] = ThreadPoolExecutor(max_workers=w, thread_name_prefix="dlojax")
    outs = list(pool.map(piece, range(w)))
    joined = jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs), *outs)
    if pad:
        joined = jax.tree_util.tree_map(lambda x: x[:b], joined)
    return joined

