"""The walk's carry inside its scan: a beam's fields packed into two arrays.

XLA on CPU gives every array a step writes a kernel of its own, and for one frame a walk
step is all small kernels whose launch costs more than their arithmetic: with a field
each, and each value of the chosen candidate picked on its own, a step at N = 32 ran 68
kernels; packed, and compact (see :func:`dlojax.labeling.walk.walk_start`), about 26
(counted in a profile of the labeling).
"""

from __future__ import annotations

import jax.numpy as jnp

# The walk's carry inside its scan: a Beam's fields (and the current point, the length
# and direction of the last chord) packed into two arrays, floats and ints. XLA on CPU
# gives every array a step writes a kernel of its own, and for one frame a walk step is
# all small kernels whose launch costs more than their arithmetic: with a field each,
# and each value of the chosen candidate picked on its own, a step at N = 32 ran 68
# kernels; packed, and compact (see walk_start), about 26 (counted in a profile of the
# labeling).
Carry = tuple  # (f (K, 15) float, i (K, 11 + M + N) int32)
_FLOATS = {"score": 0, "bend": 1, "arc_last": 2, "back": 3, "gain0": 4, "chord_len": 5,
           "tan": slice(6, 9), "point": slice(9, 12), "chord_dir": slice(12, 15)}
_INTS = {"alive": 0, "cur": 1, "prev": 2, "prev2": 3, "npts": 4, "slot": 5, "skipped": 6,
         "head": slice(7, 11)}  # then visited (M) from _VISITED, then order (the last N)
_VISITED = _INTS["head"].stop
_BOOLS = ("alive", "skipped", "visited")


def pack(*, tan, point, chord_dir, head, visited, order, **scalar) -> Carry:
    """The carry of a walk's fields (those of :class:`Beam` and ``point``, the
    coordinates of row ``cur``; ``chord_len``, ``chord_dir``: length and unit direction
    of the last chord, row ``prev`` to ``cur``), leading axes alike."""
    dt = tan.dtype
    f = jnp.stack([scalar[k].astype(dt) for k, c in _FLOATS.items() if isinstance(c, int)], -1)
    i = jnp.stack([scalar[k].astype(jnp.int32) for k, c in _INTS.items() if isinstance(c, int)],
                  -1)
    return (jnp.concatenate([f, tan, point, chord_dir], -1),
            jnp.concatenate([i, head, visited, order], -1, dtype=jnp.int32))


def write(carry: Carry, floats, ints, writes, n) -> Carry:
    """``carry`` with new values of its fields written column by column in place, each
    array by one elementwise expression (XLA: one kernel): ``floats``, ``ints`` map every
    scalar and 3-vector field to (value, hit): the value is written where ``hit`` (None:
    everywhere); ``writes`` (name, at, value, hit, width): ``value`` into column ``at``
    of field ``name`` (head, visited, order) where ``hit``."""
    f, i = carry

    def put(x, col, val, hit):
        w = jnp.arange(x.shape[-1]) == col
        if hit is not None:
            w = w & hit[..., None]
        return jnp.where(w, val.astype(x.dtype)[..., None], x)

    for name, (val, hit) in floats.items():
        cols = _FLOATS[name]
        if isinstance(cols, int):
            f = put(f, cols, val, hit)
        else:
            for j in range(cols.stop - cols.start):
                f = put(f, cols.start + j, val[..., j], hit)
    for name, (val, hit) in ints.items():
        i = put(i, _INTS[name], val, hit)
    start = {"head": _INTS["head"].start, "visited": _VISITED, "order": i.shape[-1] - n}
    for name, at, val, hit, width in writes:
        c = jnp.arange(i.shape[-1]) - start[name]
        w = (c == at[..., None]) & (c < width) & hit[..., None]
        i = jnp.where(w, jnp.asarray(val, i.dtype)[..., None], i)
    return f, i


class WalkView:
    """Named views of a :data:`Carry` (``n``: markers, the length of ``order``)."""

    def __init__(self, carry: Carry, n: int):
        self.f, self.i = carry
        self.n = n

    def __getattr__(self, name):
        if name in _FLOATS:
            return self.f[..., _FLOATS[name]]
        if name in _INTS:
            x = self.i[..., _INTS[name]]
        elif name == "visited":
            x = self.i[..., _VISITED:-self.n]
        elif name == "order":
            return self.i[..., -self.n:]
        else:
            raise AttributeError(name)
        return x.astype(bool) if name in _BOOLS else x
