"""The walk's state (:class:`WalkState`) and its carry inside the scan: the same fields
packed into two arrays.

A walk step reads a :class:`WalkState`, the K entries of one start's beam; between steps
it travels packed (:func:`pack`, :func:`write`; :func:`unpack` reads it back). XLA on
CPU gives every array a step writes a kernel of its own, and for one frame a walk step is
all small kernels whose launch costs more than their arithmetic: with a field each, and
each value of the chosen candidate picked on its own, a step at N = 32 ran 68 kernels;
packed, and compact (see :func:`dlojax.labeling.walk.walk_start`), about 26 (counted in
a profile of the labeling). Reading the fields back is slices of the two arrays, which
XLA fuses into the kernels that use them: unpacking adds none.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


class WalkState(NamedTuple):
    """The state of a walk: its beam's K entries (leading axes ``...``: (K,) for a beam,
    none for one entry under ``vmap``). That of :class:`dlojax.labeling.walk.Beam`, and
    the current point and the last chord, which every step reads."""

    score: jax.Array  # (...,) nats
    bend: jax.Array  # (...,) sum of theta^2, radians^2
    arc_last: jax.Array  # (...,) arc length of the last step, metres
    back: jax.Array  # (...,) metres the current point lies before its slot (a merge: half a gap)
    gain0: jax.Array  # (...,) nats: gain of the first step (theta free), re-scored at the end
    chord_len: jax.Array  # (...,) metres: length of the last chord, row prev to cur
    tan: jax.Array  # (..., 3) unit tangent at the current point (where npts >= 3)
    point: jax.Array  # (..., 3) metres: the current point, row cur
    chord_dir: jax.Array  # (..., 3) unit direction of the last chord
    alive: jax.Array  # (...,) bool: may still extend
    cur: jax.Array  # (...,) int32 row of the current point
    prev: jax.Array  # (...,) int32 row of the previous point
    prev2: jax.Array  # (...,) int32 row of the one before
    npts: jax.Array  # (...,) int32 points on the chain
    slot: jax.Array  # (...,) int32 relative slot of the current point
    skipped: jax.Array  # (...,) bool: the last step passed over hidden markers
    head: jax.Array  # (..., 4) int32 rows of the first four chain points (-1 where none yet)
    visited: jax.Array  # (..., M) bool: rows on the chain
    order: jax.Array  # (..., N) int32 row at each relative slot, -1 where none


Carry = tuple
"""A packed :class:`WalkState`: (f (..., 15) float, i (..., 11 + M + N) int32)."""

# Columns of each field in the packed arrays: f holds the floats, i the ints and bools
# (as 0/1), then visited (M columns) from _VISITED, then order (the last N).
_FLOATS = {"score": 0, "bend": 1, "arc_last": 2, "back": 3, "gain0": 4, "chord_len": 5,
           "tan": slice(6, 9), "point": slice(9, 12), "chord_dir": slice(12, 15)}
_INTS = {"alive": 0, "cur": 1, "prev": 2, "prev2": 3, "npts": 4, "slot": 5, "skipped": 6,
         "head": slice(7, 11)}
_VISITED = _INTS["head"].stop
_BOOLS = ("alive", "skipped", "visited")


def pack(state: WalkState) -> Carry:
    """The carry of ``state`` (floats in the dtype of ``state.tan``)."""
    dt = state.tan.dtype
    f = jnp.stack([getattr(state, k).astype(dt) for k, c in _FLOATS.items()
                   if isinstance(c, int)], -1)
    i = jnp.stack([getattr(state, k).astype(jnp.int32) for k, c in _INTS.items()
                   if isinstance(c, int)], -1)
    return (jnp.concatenate([f, state.tan, state.point, state.chord_dir], -1),
            jnp.concatenate([i, state.head, state.visited, state.order], -1,
                            dtype=jnp.int32))


def unpack(carry: Carry, n: int) -> WalkState:
    """The :class:`WalkState` of a carry (``n``: N, the length of ``order``): slices,
    which XLA fuses with their readers (no kernels of their own), and unread fields cost
    nothing."""
    f, i = carry
    return WalkState(
        **{name: f[..., c] for name, c in _FLOATS.items()},
        **{name: i[..., c].astype(bool) if name in _BOOLS else i[..., c]
           for name, c in _INTS.items()},
        visited=i[..., _VISITED:-n].astype(bool), order=i[..., -n:])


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
