"""Compiler options for dlojax's own top-level ``jax.jit`` calls.

XLA on CPU hands the elementwise work of larger arrays to a library ("ynn") whose kernels
carry a high fixed cost. The labeling walk vmaps many frames' walks together (see
:func:`dlojax.labeling.chunk_frames`), and each of a walk step's some sixty small kernels
then paid that cost: the chunked walk ran about 2x slower with it. dlojax turns it off
for its own computations only, through
``jax.jit(..., compiler_options=...)``; nothing process-wide (``XLA_FLAGS``) is touched.

Inside your own ``jax.jit`` around :func:`dlojax.label` or :func:`dlojax.estimate`, the
options of your jit apply (JAX takes compiler options from the top-level jit only); pass
``compiler_options=dlojax.xla.compiler_options()`` to it for the same speed.
"""

from __future__ import annotations

import functools
import threading

import jax
import numpy as np

from dlojax.parallel import concrete

__all__ = ["compiler_options", "jit"]

OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": ""}
"""What :func:`compiler_options` asks for: no library fusions on CPU (an empty list)."""


@functools.cache
def compiler_options() -> dict | None:
    """:data:`OPTIONS` where this JAX and XLA know them (probed once), else None."""
    opts = dict(OPTIONS)
    try:
        jax.jit(lambda x: x + 1, compiler_options=opts).lower(np.float32(0)).compile()
    except Exception:  # an older or newer XLA without the option: its defaults
        return None
    return opts


def jit(fn, **kw):
    """``jax.jit(fn, **kw)`` with :func:`compiler_options`, applied where the call is
    top-level; called inside another trace, the plain ``jax.jit(fn, **kw)``, which JAX
    inlines into the outer computation (whose options then apply)."""
    inner = jax.jit(fn, **kw)
    outer = []
    lock = threading.Lock()  # the cores' threads make their first call together

    @functools.wraps(fn)
    def call(*args, **kwargs):
        if not all(map(concrete, jax.tree_util.tree_leaves((args, kwargs)))):
            return inner(*args, **kwargs)
        if not outer:
            with lock:
                if not outer:
                    outer.append(jax.jit(fn, compiler_options=compiler_options(), **kw))
        try:
            return outer[0](*args, **kwargs)
        except ValueError as e:  # a trace of concrete closure values inside a user's jit
            if "compiler_options" not in str(e):
                raise
            return inner(*args, **kwargs)

    return call
