"""Per-frame status codes and their summary: plain numpy, so that the file formats and the
command line use them without importing JAX."""

from __future__ import annotations

import numpy as np

__all__ = ["FrameStatus", "status_summary"]


class FrameStatus:
    """Per-frame result codes: 0 is a good frame, anything else says why it is not.

    Jitted code never raises on bad values; it returns one of these per frame, and
    ``ok = status == OK``.
    """

    OK = 0
    NON_FINITE = 1  # a detection had an inf, or a value that is not a number in one coordinate
    TOO_FEW = 2  # fewer than two usable detections (one, where an anchor places it)
    NO_CHAIN = 3  # no chain explains the detections well enough
    IN_DOUBT = 4  # a chain, but it fits badly or another is nearly as likely (labels kept)

    NAMES = {
        OK: "ok",
        NON_FINITE: "non-finite coordinates",
        TOO_FEW: "too few detections",
        NO_CHAIN: "no plausible chain",
        IN_DOUBT: "in doubt",
    }


def status_summary(status) -> dict[str, int]:
    """Counts of frames by reason, e.g. ``{"ok": 998, "too few detections": 2}``.

    Args:
        status: int array of shape (B,) of ``FrameStatus`` codes.
    """
    status = np.asarray(status).reshape(-1)
    codes, counts = np.unique(status, return_counts=True)
    return {FrameStatus.NAMES.get(int(c), f"code {int(c)}"): int(n) for c, n in zip(codes, counts)}
