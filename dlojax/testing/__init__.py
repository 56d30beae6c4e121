"""Aids for testing dlojax and code built on it, apart from the API.

:mod:`dlojax.testing.reference` is a plain numpy, per-frame reference of
:func:`dlojax.labeling.label` (the same algorithm, in Python loops), for checking the
jitted labeling against and for reading one frame's walk step by step.
"""
