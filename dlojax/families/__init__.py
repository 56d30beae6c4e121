"""Randomised scenario families for evaluating labeling (issue 24, item 4).

Every family draws ``B`` cables with ``N`` markers and returns a :class:`Scene`: the true
centreline (exact arc length, points evenly spaced in it, point 0 at slot 0's end, as in
:mod:`dlojax.shapes`), the true arc length of every marker along it, the markers, and the
nominal ``spacing`` (what a user would tell the labeler) and the cable's ``length``.

- :func:`hand_placed`: smooth or hanging cables whose markers sit off the nominal spacing
  gap by gap (markers taped on by hand);
- :func:`stiff`: straight runs in 3D with the curvature concentrated at a few short bends;
- :func:`loops`: overlapping loops on a table (prolate trochoids), crossings raised;
- :func:`serpentine`: straight runs on a table joined by tight U-turns;
- :func:`add_tool_strays`: the detections of a rigid tool near the cable, added to an
  :class:`dlojax.sensor.Observation`.

Line-of-sight merges are :class:`dlojax.sensor.TrackerModel` ``(merge_fraction=...)`` on
:func:`hand_placed` cables with :data:`CABLE_DEVELOP` (exact spacing).

Parameter ranges are ``(low, high)`` tuples in small NamedTuples, drawn uniformly per
cable. Each family has a ``*_DEVELOP`` range (the one the labeler is developed on) and a
``*_WIDE`` range, wider in every drawn parameter, for a generalisation table that is
reported without tuning to it. Generators take ``(key, batch, n_markers, ranges)``, with
``batch``, ``n_markers`` and ``n_points`` static (and the range values that fix shapes:
the most bends of :class:`StiffRanges`, the most markers of :class:`StrayRanges`; the
filters of :class:`LoopRanges`, applied in numpy), the other values traced; they run
jitted kernels, so a second call with the same static arguments does not recompile.

Example:
    >>> import jax
    >>> from dlojax import families
    >>> sc = families.serpentine(jax.random.PRNGKey(0), 2, 16)
    >>> sc.markers.shape, round(sc.spacing, 4), sc.length
    ((2, 16, 3), 0.0667, 1.0)
"""

from dlojax.families._common import Scene
from dlojax.families.cables import (
                                    CABLE_DEVELOP,
                                    CABLE_WIDE,
                                    HAND_DEVELOP,
                                    HAND_WIDE,
                                    STIFF_DEVELOP,
                                    STIFF_WIDE,
                                    HandRanges,
                                    StiffRanges,
                                    hand_placed,
                                    stiff,
)
from dlojax.families.strays import (
                                    STRAYS_DEVELOP,
                                    STRAYS_WIDE,
                                    StrayRanges,
                                    add_tool_strays,
                                    tool_configuration,
)
from dlojax.families.table import (
                                    LOOPS_DEVELOP,
                                    LOOPS_WIDE,
                                    SERPENTINE_DEVELOP,
                                    SERPENTINE_WIDE,
                                    TIGHT_LOOPS_DEVELOP,
                                    TIGHT_LOOPS_WIDE,
                                    LoopRanges,
                                    SerpentineRanges,
                                    loop_arc,
                                    loop_parameters,
                                    loops,
                                    serpentine,
)

__all__ = [
    "Scene", "HandRanges", "StiffRanges", "LoopRanges", "SerpentineRanges", "StrayRanges",
    "HAND_DEVELOP", "HAND_WIDE", "CABLE_DEVELOP", "CABLE_WIDE", "STIFF_DEVELOP",
    "STIFF_WIDE", "LOOPS_DEVELOP", "LOOPS_WIDE", "TIGHT_LOOPS_DEVELOP", "TIGHT_LOOPS_WIDE",
    "SERPENTINE_DEVELOP", "SERPENTINE_WIDE", "STRAYS_DEVELOP", "STRAYS_WIDE",
    "hand_placed", "stiff", "loops", "loop_parameters", "loop_arc", "serpentine",
    "tool_configuration", "add_tool_strays",
]
