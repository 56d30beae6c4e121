"""Small analytic cable generators for the labeling tests (numpy, metres).

Each returns marker positions (N, 3) at arc lengths ``k * spacing`` of an analytic curve
of known arc-length parametrisation, so the true slot of each marker is its index.
"""

import numpy as np


def line(n, spacing):
    s = np.arange(n) * spacing
    d = np.array([1.0, 2.0, 2.0]) / 3.0
    return s[:, None] * d[None, :]


def arc(n, spacing, curvature):
    s = np.arange(n) * spacing
    r = 1.0 / curvature
    return np.stack([r * np.sin(s / r), r * (1 - np.cos(s / r)), np.zeros_like(s)], -1)


def helix(n, spacing, radius, pitch):
    s = np.arange(n) * spacing
    c = np.sqrt((2 * np.pi * radius) ** 2 + pitch**2)
    t = 2 * np.pi * s / c
    return np.stack([radius * np.cos(t), radius * np.sin(t), pitch * t / (2 * np.pi)], -1)


def smooth(rng, n, length=1.0, max_curv=8.0, n_fine=2000):
    """A random smooth 3D curve of exact length: integrate a smooth random curvature
    vector (two Fourier modes per component) along arc length; markers at k*spacing."""
    s = np.linspace(0, length, n_fine + 1)
    ds = s[1] - s[0]
    coef = rng.normal(size=(2, 3, 2)) * max_curv / 2.5
    w = np.zeros((n_fine + 1, 3))
    for f in range(3):
        w[:, f] = sum(coef[c, f, 0] * np.sin((c + 1) * np.pi * s / length + coef[c, f, 1])
                      for c in range(2))
    t = np.zeros((n_fine + 1, 3))
    t[0] = _unit(rng.normal(size=3))
    for i in range(n_fine):
        v = t[i] + np.cross(w[i], t[i]) * ds
        t[i + 1] = _unit(v)
    x = np.concatenate([np.zeros((1, 3)), np.cumsum((t[1:] + t[:-1]) / 2 * ds, 0)])
    seg = np.linalg.norm(np.diff(x, axis=0), axis=1)
    cum = np.concatenate([[0], np.cumsum(seg)])
    sk = np.linspace(0, cum[-1], n)
    return np.stack([np.interp(sk, cum, x[:, c]) for c in range(3)], -1)


def _unit(v):
    return v / np.linalg.norm(v)


def random_rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def observe(rng, markers, noise=0.25e-3, m_rows=None, hide=(), ghosts=()):
    """Shuffle markers into rows with noise; hidden slots dropped, ghost rows appended,
    NaN padding to ``m_rows``. Returns (points (M,3), true labels (M,), true order (N,))."""
    n = markers.shape[0]
    keep = [k for k in range(n) if k not in set(hide)]
    rows = [markers[k] + rng.normal(scale=noise, size=3) for k in keep]
    lab = list(keep)
    for g in ghosts:
        rows.append(np.asarray(g, float))
        lab.append(-1)
    m = m_rows or len(rows)
    while len(rows) < m:
        rows.append(np.full(3, np.nan))
        lab.append(-1)
    perm = rng.permutation(m)
    pts = np.array(rows)[perm]
    labels = np.array(lab)[perm]
    order = np.full(n, -1)
    for r, k in enumerate(labels):
        if k >= 0:
            order[k] = r
    return pts, labels, order


def observe_all(rng, cases, m_rows):
    """Frames of ``(markers, hide, ghosts)`` cases, observed in turn (see :func:`observe`),
    anchored at each cable's slot 0. Returns (points (B, M, 3), labels (B, M),
    anchors (B, 3))."""
    pts, labels, anchors = [], [], []
    for mk, hide, ghosts in cases:
        p, lab, _ = observe(rng, mk, m_rows=m_rows, hide=hide, ghosts=ghosts)
        pts.append(p)
        labels.append(lab)
        anchors.append(mk[0])
    return np.stack(pts), np.stack(labels), np.stack(anchors)


def assert_same_labeling(got, ref, score_atol=1e-3):
    """A :class:`dlojax.spec.Labeling` equals the numpy reference's: status, order,
    labels, and the scores of the frames that are ok (float32 against float64: tight
    bends, whose angles the walk's float32 approximations judge, need more slack)."""
    # the reference chooses the chain, it does not judge it: a frame in doubt is one the
    # reference labels ok (the judgement is tested in test_labeling_doubt.py)
    from dlojax.spec import FrameStatus

    status = np.asarray(got.status)
    np.testing.assert_array_equal(np.where(status == FrameStatus.IN_DOUBT, FrameStatus.OK,
                                           status), ref.status)
    np.testing.assert_array_equal(np.asarray(got.order), ref.order)
    np.testing.assert_array_equal(np.asarray(got.labels), ref.labels)
    ok = ref.ok
    np.testing.assert_allclose(np.asarray(got.score)[ok], ref.score[ok], rtol=1e-4,
                               atol=score_atol)


def assert_same_batch_result(a, b):
    """Two results (``Labeling`` or ``Estimate``) of the same frames by programs of other
    batch sizes (cut over threads, sharded, whole): every integer and boolean field
    exactly; scores to float32 ulps; the confidence, a posterior over the distinct
    chains the beams kept, to 0.01 (an ulp can swap a chain far from the best in or out
    of a beam, never the chosen one); positions to 20 micrometres (the refinement's
    iterations from ulp-apart starts, where hidden markers are filled in)."""
    for name, x, y in zip(a._fields, a, b, strict=True):
        x, y = np.asarray(x), np.asarray(y)
        if name == "confidence":
            np.testing.assert_allclose(x, y, atol=1e-2, err_msg=name)
        elif name in ("markers", "curve"):
            np.testing.assert_allclose(x, y, atol=2e-5, err_msg=name)
        elif np.issubdtype(x.dtype, np.floating):
            np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6, err_msg=name)
        else:
            np.testing.assert_array_equal(x, y, err_msg=name)
