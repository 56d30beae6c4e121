"""Properties under hypothesis ("nothing lost, nothing crashes"): random cables, marker
counts N, detection counts from 0 to 3N and tracker faults, against `label`, `estimate`,
`track` and `reconstruct`.

The cables are this file's own (a helix of given curvature and torsion, which is a line
or a planar arc at the extremes, in a random pose, markers at the spacing with noise,
some hidden, strays far from the cable), not the library's simulator, so that the truth
is independent of the code under test.

Compiling is the cost: JAX compiles the labeling for every (B, M, N) and set of static
options, seconds to tens of seconds each on a CPU. The default profile ("ci": few
examples, derandomized, so that CI is reproducible) draws N from :data:`N_CI` (the fault
properties from :data:`N_FAULTS`) and pads every call to B = :data:`B` frames and
M = :func:`rows` rows, so that every example of a property reuses a handful of programs,
and batches several drawn frames into one call; the file runs in about a minute.
``DLOJAX_HYPOTHESIS_PROFILE=long`` runs 200 examples a property
(``DLOJAX_HYPOTHESIS_EXAMPLES`` to change it), N from 2 to 64, every frame's hidden
markers drawn freely and recordings of 1 to 48 frames: new shapes compile as N and T
change, and a frame in doubt at N = 64 costs minutes of wide search, so it takes many
hours::

    DLOJAX_HYPOTHESIS_PROFILE=long python3 -m pytest -o addopts="" -q tests/test_properties.py

Frames near a tie are left out of the invariance comparisons: a frame is compared only
where both calls label it ``ok`` (no frame in doubt) with ``confidence`` at least
:data:`SURE`; every batch starts with an easy frame (no hidden marker, no stray, a gentle
bend) that must be compared, so that no example passes vacuously.

Faults found by the properties are pinned by tests at the end (shrunk examples, once
``xfail(strict=True)``, now fixed). The properties allow for one case: duplicate
detections among the walks' starts, which no order of rows tells apart
(:func:`starts_tied`).
"""

import os

import jax
import numpy as np
import pytest
from hypothesis import HealthCheck, given, note, settings
from hypothesis import strategies as st

import dlojax
from dlojax import FrameStatus
from dlojax import field as F
from dlojax import labeling as L
from dlojax.spec import DLOSpec

# --- profiles ------------------------------------------------------------------------

_COMMON = dict(deadline=None, database=None, print_blob=True,
               suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                      HealthCheck.filter_too_much])
settings.register_profile("dlojax-ci", max_examples=12, derandomize=True, **_COMMON)
settings.register_profile("dlojax-long", derandomize=False, **_COMMON,
                          max_examples=int(os.environ.get("DLOJAX_HYPOTHESIS_EXAMPLES", 200)))
_CHOICE = os.environ.get("DLOJAX_HYPOTHESIS_PROFILE", "ci")
if _CHOICE not in ("ci", "long"):
    raise ValueError(f"DLOJAX_HYPOTHESIS_PROFILE must be 'ci' or 'long', got {_CHOICE!r}")
PROFILE = f"dlojax-{_CHOICE}"
LONG = _CHOICE == "long"


def _settings(ci_examples):
    """The profile, with ``ci_examples`` examples in the default one."""
    base = settings.get_profile(PROFILE)
    return settings(base, max_examples=base.max_examples if LONG else ci_examples)


# --- shapes that each compile once ----------------------------------------------------

N_CI = (2, 5, 12)
"""Marker counts of the default profile (the long one draws 2 to 64)."""
B = 16
"""Frames in every call: the fresh labelings inside `track` go in batches of 16 as
well, so that they reuse the labeling that the label properties compile."""
N_FAULTS = (2, 5)
"""N of the fault properties in the default profile (frames in doubt are searched wide;
at N = 12 and 40 rows that search costs some ten seconds a call on a CI core)."""


SURE = 0.9
"""Least confidence of a frame compared in the invariance properties."""


def rows(n):
    """M for N markers in the default profile: 3N detections and a spare row (for a
    duplicate), in multiples of 8."""
    return 8 * -(-(3 * n + 1) // 8)


def _n_and_m(ns=N_CI):
    if not LONG:
        return st.sampled_from(ns).map(lambda n: (n, rows(n)))
    return st.integers(2, 64).map(lambda n: (n, rows(n)))


# --- cables of our own ----------------------------------------------------------------


def helix(n, spacing, kappa, tau):
    """(n, 3) markers at arc lengths ``k * spacing`` on a helix of curvature ``kappa`` and
    torsion ``tau`` (a line at 0, 0; a planar arc at tau = 0): marker 0 at the origin,
    leaving along x."""
    s = np.arange(n) * spacing
    w2 = kappa**2 + tau**2
    if w2 < 1e-12:
        return s[:, None] * np.array([1.0, 0.0, 0.0])
    phi = s * np.sqrt(w2)
    r, c = kappa / w2, tau / w2
    return np.stack([r * np.sin(phi), r * (1 - np.cos(phi)), c * phi], -1)


def rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def far_strays(rng, markers, count, spacing):
    """``count`` points at least 5 spacings from every marker and 3 from each other."""
    centre = markers.mean(0)
    reach = np.max(np.linalg.norm(markers - centre, axis=1))
    out = []
    while len(out) < count:
        u = rng.normal(size=3)
        p = centre + u / np.linalg.norm(u) * (reach + spacing * rng.uniform(5, 12))
        if (np.min(np.linalg.norm(markers - p, axis=1)) >= 5 * spacing
                and all(np.linalg.norm(p - q) >= 3 * spacing for q in out)):
            out.append(p)
    return np.array(out).reshape(-1, 3)


class Frame:
    """One frame's detections (K, 3) float64, their true slots (K,) (-1: stray), the
    anchor (3,) (slot 0's true position) and what was done to it."""

    def __init__(self, points, truth, anchor, note):
        self.points, self.truth, self.anchor, self.note = points, truth, anchor, note


FAULTS = ("duplicate", "coincident", "empty", "nan_coord", "inf", "collapsed", "one", "two",
          "far")


@st.composite
def frames(draw, n, spacing, kind="clean"):
    """A frame of an N-marker cable. ``kind``: ``"easy"`` (every marker seen, gentle bend,
    low noise, no stray), ``"clean"`` (any bend up to a half turn and 0.6 rad a gap, some
    markers hidden, strays far away: up to 3N detections) or ``"fault"`` (a clean frame,
    then one of :data:`FAULTS`)."""
    easy = kind == "easy"
    length = (n - 1) * spacing
    max_turn = min(np.pi / 2, 0.3 * (n - 1)) if easy else min(np.pi, 0.6 * (n - 1))
    turn = draw(st.floats(0, max_turn))  # total turning over the cable
    pitch = draw(st.floats(0, np.pi / 2))  # 0: a planar arc, pi/2: a line
    w = turn / length
    mk = helix(n, spacing, w * np.cos(pitch), w * np.sin(pitch))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    mk = mk @ rotation(rng).T + rng.uniform(-1, 1, 3)
    anchor = mk[0].copy()
    noise = draw(st.sampled_from([0.0, 0.003] if easy else [0.0, 0.003, 0.01, 0.02]))
    seen = mk + rng.normal(0, noise * spacing, mk.shape)
    # (the default profile hides at most half of a long cable's markers: frames of strays
    # alone, or one detection, are in doubt and searched wide, some ten seconds a call at
    # N = 12 on a CI core; they are drawn at the smaller N)
    most = n if LONG or n <= max(N_FAULTS) else n // 2
    hidden = set() if easy else draw(st.sets(st.integers(0, n - 1), max_size=most))
    keep = [k for k in range(n) if k not in hidden]
    n_strays = 0 if easy else draw(st.integers(0, 3 * n - len(keep)))
    pts = np.concatenate([seen[keep], far_strays(rng, mk, n_strays, spacing)])
    truth = np.array(keep + [-1] * n_strays, int)
    what = f"{kind} turn={turn:.3f} pitch={pitch:.3f} noise={noise} hidden={sorted(hidden)}"
    what += f" strays={n_strays}"
    if kind == "fault":
        fault = draw(st.sampled_from(FAULTS))
        pts, truth = _fault(fault, pts, truth, rng, spacing)
        what += f" fault={fault}"
    perm = rng.permutation(len(pts))
    return Frame(pts[perm], truth[perm], anchor, what)


def _fault(fault, pts, truth, rng, spacing):
    k = len(pts)
    pick = int(rng.integers(k)) if k else 0
    if fault in ("duplicate", "coincident") and k:
        # (coincident: 2e-6 m at a 2 cm spacing, apart in float32 at a few metres)
        extra = pts[pick] + (1e-4 * spacing if fault == "coincident" else 0.0)
        return np.concatenate([pts, extra[None]]), np.append(truth, truth[pick])
    if fault == "empty":
        return pts[:0], truth[:0]
    if fault in ("nan_coord", "inf") and k:
        pts = pts.copy()
        pts[pick, rng.integers(3)] = np.nan if fault == "nan_coord" else -np.inf
        return pts, truth
    if fault == "collapsed" and k:
        return np.repeat(pts[pick:pick + 1], k, 0), np.full(k, -1)
    if fault in ("one", "two"):
        keep = rng.permutation(k)[:1 if fault == "one" else 2]
        return pts[keep], truth[keep]
    if fault == "far" and k:
        pts = pts.copy()
        pts[pick] = pts[pick] + 1e5 * rotation(rng)[0]
        return pts, np.where(np.arange(k) == pick, -1, truth)
    return pts, truth


def stack(fs, m, b=B):
    """Frames padded to (b, m, 3) with NaN rows and empty frames. Returns points float64
    (b, m, 3), truth (b, m) (-1: stray or empty row), anchors (b, 3), detections (b,)."""
    pts = np.full((b, m, 3), np.nan)
    truth = np.full((b, m), -1)
    anchors = np.zeros((b, 3))
    count = np.zeros(b, int)
    for i, f in enumerate(fs):
        k = len(f.points)
        pts[i, :k], truth[i, :k], anchors[i], count[i] = f.points, f.truth, f.anchor, k
    return pts, truth, anchors, count


@st.composite
def batches(draw, kind="clean", most=B - 1, ns=N_CI):
    """(spec, m, frames): an easy frame first, then 0 to ``most`` frames of ``kind``, all
    of one N (from ``ns`` in the default profile) and spacing."""
    n, m = draw(_n_and_m(ns))
    spacing = draw(st.sampled_from([0.02, 0.05, 0.1]))
    fs = [draw(frames(n, spacing, "easy"))]
    fs += draw(st.lists(frames(n, spacing, kind), max_size=most))
    for i, f in enumerate(fs):
        note(f"frame {i}: {f.note}")
    return DLOSpec(n, spacing), m, fs


def _label(pts, spec, anchors=None, params=None):
    """`label` with the field's default parameters passed explicitly (as `track` passes
    them), float32 points, and the result in numpy."""
    params = F.default_params(spec) if params is None else params
    lab = dlojax.label(np.asarray(pts, np.float32), spec, params, anchor=anchors)
    return jax.tree_util.tree_map(np.asarray, lab)


# --- what every labeling must be -------------------------------------------------------


def check_labeling(lab, pts, n, has_anchor, tracked=False):
    """The contract of a :class:`dlojax.spec.Labeling` of ``pts`` (B, M, 3), whatever the
    frames hold: nothing raised, every frame accounted for and flagged.

    ``tracked``: a labeling from `track`, which may carry a chain with one seen marker
    or none, anchored or not (the motion says which markers the detections are, and that
    the others are strays)."""
    b, m = pts.shape[:2]
    order, labels = np.asarray(lab.order), np.asarray(lab.labels)
    status, ok, conf = np.asarray(lab.status), np.asarray(lab.ok), np.asarray(lab.confidence)
    score = np.asarray(lab.score)
    assert order.shape == (b, n) and labels.shape == (b, m)
    assert order.dtype == np.int32 and labels.dtype == np.int32 and status.dtype == np.int32
    assert ok.dtype == np.bool_ and status.shape == ok.shape == conf.shape == (b,)
    assert np.all(np.isin(status, list(FrameStatus.NAMES)))
    np.testing.assert_array_equal(ok, status == FrameStatus.OK)
    assert np.all(np.isfinite(conf) & (conf >= 0) & (conf <= 1 + 1e-6)), conf
    finite = np.all(np.isfinite(pts), -1)
    empty = np.all(np.isnan(pts), -1)
    bad = np.any(~finite & ~empty, -1)
    fewest = 1 if has_anchor else 2
    few = finite.sum(-1) < fewest
    np.testing.assert_array_equal(status == FrameStatus.NON_FINITE, bad)
    np.testing.assert_array_equal(status == FrameStatus.TOO_FEW, few & ~bad)
    labelled = ok | (status == FrameStatus.IN_DOUBT)
    for i in range(b):
        o = order[i]
        rows_ = o[o >= 0]
        assert np.all((o >= -1) & (o < m)), (i, o)
        assert len(set(rows_.tolist())) == len(rows_), (i, o)  # no detection twice
        assert np.all(finite[i, rows_]), (i, o)  # only detections are slotted
        want = np.full(m, -1)
        want[rows_] = np.flatnonzero(o >= 0)
        np.testing.assert_array_equal(labels[i], want, err_msg=f"frame {i}")
        if labelled[i]:
            # (a tracked chain may have every marker hidden, its detections strays)
            assert tracked or len(rows_) >= fewest, (i, o)
            assert np.isfinite(score[i]), (i, o, score[i])
        else:
            assert np.all(o == -1), (i, status[i], o)


# --- labels: invariances ---------------------------------------------------------------


def _compared(a, b):
    """Frames both labelings are sure of (ok, confidence >= SURE)."""
    return a.ok & b.ok & (a.confidence >= SURE) & (b.confidence >= SURE)


_END_SCORES = jax.jit(jax.vmap(L.end_scores, (0, 0, None)))


def starts_tied(pts, spec, anchors=None):
    """(B,) frames whose walks' starts (the :data:`dlojax.labeling.DEFAULT_STARTS` most
    end-like detections) are picked among rows tied in both the end score and the
    distance from the detections' centroid (duplicate detections): there the rows'
    order decides, and a detection and its duplicate may swap labels."""
    valid = np.all(np.isfinite(pts), -1)
    p = np.where(valid[..., None], pts, 0.0).astype(np.float32)
    es = np.array(_END_SCORES(p, valid, np.float32(spec.mean_spacing)))
    if anchors is not None:  # the detection nearest the anchor always starts
        d = np.where(valid, np.linalg.norm(pts - anchors[:, None], axis=-1), np.inf)
        es[np.arange(len(es)), np.argmin(d, 1)] = np.inf
    w = valid[..., None].astype(np.float32)
    centre = (p * w).sum(1) / np.maximum(w.sum(1), 1.0)
    far = np.where(valid, np.linalg.norm(p - centre[:, None], axis=-1), -np.inf)
    k = L.DEFAULT_STARTS
    if es.shape[1] <= k:  # every detection starts
        return np.zeros(len(es), bool)
    key = np.stack([es, far], -1)  # (B, M, 2), ranked by es, then far
    order = np.lexsort((-far, -es), axis=-1)
    ranked = np.take_along_axis(key, order[..., None], 1)
    cut = np.all(ranked[:, k - 1] == ranked[:, k], -1)
    return (valid.sum(1) > k) & cut


def _anchored(spec, drawn):
    """Whether a call takes the anchor: as drawn, except at an N whose anchorless
    labeling the default profile does not compile otherwise."""
    return drawn or not (LONG or spec.n_markers in N_FAULTS)


@_settings(20)
@given(batches(), st.integers(0, 2**32 - 1), st.booleans())
def test_labels_follow_the_rows_under_permutation(batch, seed, anchored):
    """Each detection keeps its label when the rows are shuffled (with the anchor or
    without: then slot 0 is the end nearer the origin), except where the walks' starts
    are duplicate detections, which only the rows' order tells apart
    (:func:`starts_tied`)."""
    spec, m, fs = batch
    pts, _, anchors, count = stack(fs, m)
    anchored = _anchored(spec, anchored)
    anchors = anchors if anchored else None
    rng = np.random.default_rng(seed)
    perm = np.tile(np.arange(m), (B, 1))
    for i, k in enumerate(count):
        perm[i, :k] = rng.permutation(k)  # new row j holds old row perm[j]
    moved = np.take_along_axis(pts, perm[..., None], 1)
    a = _label(pts, spec, anchors)
    b = _label(moved, spec, anchors)
    check_labeling(a, pts, spec.n_markers, anchored)
    check_labeling(b, moved, spec.n_markers, anchored)
    same = _compared(a, b)
    assert same[0], "the easy frame is not labelled ok and sure"
    same &= ~starts_tied(pts, spec, anchors)  # duplicates: only the row order differs
    got = np.take_along_axis(a.labels, perm, 1)  # each detection's label, in the new rows
    np.testing.assert_array_equal(b.labels[same], got[same])


@_settings(20)
@given(batches(), st.integers(0, 2**32 - 1), st.booleans())
def test_labels_do_not_change_under_rigid_motion(batch, seed, anchored):
    """Points and anchor rotated and moved together: the same labels. Without an anchor
    (slot 0 the end nearer the origin) the motion is a rotation about the origin."""
    spec, m, fs = batch
    pts, _, anchors, _ = stack(fs, m)
    anchored = _anchored(spec, anchored)
    rng = np.random.default_rng(seed)
    rot, shift = rotation(rng), rng.uniform(-2, 2, 3) if anchored else np.zeros(3)
    a = _label(pts, spec, anchors if anchored else None)
    b = _label(pts @ rot.T + shift, spec, anchors @ rot.T + shift if anchored else None)
    check_labeling(b, pts, spec.n_markers, anchored)
    same = _compared(a, b)
    assert same[0], "the easy frame is not labelled ok and sure"
    np.testing.assert_array_equal(b.labels[same], a.labels[same])
    np.testing.assert_array_equal(b.order[same], a.order[same])


@_settings(20)
@given(batches(), st.integers(0, 2**32 - 1))
def test_empty_rows_change_nothing(batch, seed):
    """NaN rows put between a frame's detections (M fixed): the same labels, in the
    detections' new rows."""
    spec, m, fs = batch
    pts, _, anchors, count = stack(fs, m)
    rng = np.random.default_rng(seed)
    # the same detections, in their order, with the frame's NaN rows put between them
    spread = np.full_like(pts, np.nan)
    where = np.zeros((B, m), int)
    for i, k in enumerate(count):
        where[i, :k] = np.sort(rng.choice(m, k, replace=False))
        spread[i, where[i, :k]] = pts[i, :k]
    a = _label(pts, spec, anchors)
    b = _label(spread, spec, anchors)
    check_labeling(b, spread, spec.n_markers, True)
    same = _compared(a, b)
    assert same[0], "the easy frame is not labelled ok and sure"
    for i in np.flatnonzero(same):
        k = count[i]
        np.testing.assert_array_equal(b.labels[i, where[i, :k]], a.labels[i, :k])
        assert np.all(np.delete(b.labels[i], where[i, :k]) == -1)


@_settings(8)
@given(batches(ns=(5,)), st.integers(1, 16))
def test_more_empty_rows_change_nothing(batch, extra):
    """M grows (a compile more: in the default profile N = 5 only, 8 rows more)."""
    spec, m, fs = batch
    pts, _, anchors, _ = stack(fs, m)
    wider = np.concatenate([pts, np.full((B, extra if LONG else 8, 3), np.nan)], 1)
    a = _label(pts, spec, anchors)
    b = _label(wider, spec, anchors)
    check_labeling(b, wider, spec.n_markers, True)
    same = _compared(a, b)
    assert same[0]
    np.testing.assert_array_equal(b.labels[same][:, :m], a.labels[same])
    np.testing.assert_array_equal(b.order[same], a.order[same])


@_settings(20)
@given(batches(), st.floats(-3, 3))
def test_labels_do_not_change_with_the_unit(batch, log10_scale):
    """Points, anchor and spacing scaled together (and the tracker's noise with them:
    the field's default noise is absolute, 0.25 mm, so the scale-free statement is about
    a tracker whose noise scales as well)."""
    spec, m, fs = batch
    pts, _, anchors, _ = stack(fs, m)
    c = 10.0 ** log10_scale
    big = DLOSpec(spec.n_markers, spec.spacing * c)
    a = _label(pts, spec, anchors)
    b = _label(pts * c, big, anchors * c, F.default_params(big, noise_std=F.NOISE_STD * c))
    check_labeling(b, pts, spec.n_markers, True)
    same = _compared(a, b)
    assert same[0], "the easy frame is not labelled ok and sure"
    np.testing.assert_array_equal(b.labels[same], a.labels[same])


@_settings(12)
@given(batches("fault", ns=N_FAULTS), st.integers(0, 2**32 - 1))
def test_a_frame_does_not_depend_on_the_others(batch, seed):
    """Frames shuffled within the batch (fault frames among them) keep their results."""
    spec, m, fs = batch
    pts, _, anchors, _ = stack(fs, m)
    p = np.random.default_rng(seed).permutation(B)
    a = _label(pts, spec, anchors)
    b = _label(pts[p], spec, anchors[p])
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(y, x[p])


def longest_hidden_run(truth, n):
    """The most consecutive slots (0 .. n-1) no row of ``truth`` (M,) holds."""
    run = best = 0
    for k in range(n):
        run = 0 if k in truth else run + 1
        best = max(best, run)
    return best


@_settings(20)
@given(batches("clean"))
def test_easy_and_clean_frames_are_labelled_right(batch):
    """Nothing lost, nothing wrong: with the anchor, a frame with every marker seen and a
    gentle bend is ok and labelled exactly. A clean frame (bends up to a half turn, strays
    far away) that is ok and sure is labelled exactly where no marker is hidden; where
    at most 3 in a row are, its strays are left out and its markers labelled in the
    cable's order from the anchor (not exactly: a burst can be read a slot short, see
    test_a_burst_read_a_slot_short_from_the_anchor_is_not_ok). Longer runs of hidden
    markers reach the strays (5 spacings and more from every marker): the field may take
    one for a marker there (a gap up to 1.42 times its arc is within its slack)."""
    spec, m, fs = batch
    pts, truth, anchors, _ = stack(fs, m)
    lab = _label(pts, spec, anchors)
    assert lab.ok[0], "the easy frame is not ok"
    np.testing.assert_array_equal(lab.labels[0], truth[0])
    sure = lab.ok & (lab.confidence >= SURE)
    sure &= np.any(truth >= 0, -1)
    for i in np.flatnonzero(sure):
        got, want = lab.labels[i], truth[i]
        run = longest_hidden_run(want, spec.n_markers)
        if run == 0:
            np.testing.assert_array_equal(got, want, err_msg=f"frame {i}")
        elif run <= 3:
            np.testing.assert_array_equal(got[want < 0], -1, err_msg=f"frame {i}: strays")
            seen = np.flatnonzero(want >= 0)
            along = got[seen[np.argsort(want[seen])]]  # the markers' labels from slot 0 on
            assert np.all(along >= 0) and np.all(np.diff(along) > 0), (i, along)


# --- nothing crashes: label, estimate, reconstruct, track --------------------------------

def _anchor_or_none(anchors, anchored):
    return anchors if anchored else None


def check_estimate(est, lab, pts, n, samples=128):
    """An :class:`dlojax.spec.Estimate` of ``pts`` (B, M, 3) against the labeling ``lab``
    of the same call's options: the same labels, markers and curve where two markers
    are seen, NaN where not, the labeling's flag where it flagged the frame."""
    b = pts.shape[0]
    assert est.markers.shape == (b, n, 3) and est.curve.shape == (b, samples, 3)
    assert est.markers.dtype == np.float32 and est.curve.dtype == np.float32
    np.testing.assert_array_equal(est.order, lab.order)
    np.testing.assert_array_equal(est.labels, lab.labels)
    np.testing.assert_array_equal(est.confidence, lab.confidence)
    seen = (lab.order >= 0).sum(-1)
    flagged = lab.status != FrameStatus.OK
    want = np.where(flagged, lab.status,
                    np.where(seen >= 2, FrameStatus.OK, FrameStatus.TOO_FEW))
    np.testing.assert_array_equal(est.status, want)
    np.testing.assert_array_equal(est.ok, est.status == FrameStatus.OK)
    two = seen >= 2
    assert np.all(np.isfinite(est.markers[two])) and np.all(np.isfinite(est.curve[two]))
    assert np.all(np.isnan(est.markers[~two])) and np.all(np.isnan(est.curve[~two]))


@_settings(12)
@given(batches("fault", ns=N_FAULTS), st.booleans(), st.sampled_from(["float32", "float64"]))
def test_label_and_estimate_flag_faults_and_never_raise(batch, anchored, dtype):
    """Duplicate and coincident detections, all-NaN frames, a NaN coordinate or an inf,
    every detection at one point, one or two detections, a detection 100 km away; float32
    or float64 points: every frame comes back, flagged where it could not be done."""
    spec, m, fs = batch
    pts, _, anchors, _ = stack(fs, m)
    params = F.default_params(spec)
    anchor = _anchor_or_none(anchors, anchored)
    lab = jax.tree_util.tree_map(
        np.asarray, dlojax.label(pts.astype(dtype), spec, params, anchor=anchor))
    check_labeling(lab, pts, spec.n_markers, anchored)
    assert lab.score.dtype == lab.confidence.dtype == np.float32  # x64 is off
    if dtype == "float64":  # the same as its float32 copy
        for x, y in zip(lab, _label(pts, spec, anchor), strict=True):
            np.testing.assert_array_equal(x, y)
    est = jax.tree_util.tree_map(
        np.asarray, dlojax.estimate(pts.astype(dtype), spec, params, anchor=anchor))
    check_estimate(est, lab, pts, spec.n_markers)
    # the frames past the drawn ones are empty: too few, and nothing else
    assert np.all(lab.status[len(fs):] == FrameStatus.TOO_FEW)


@_settings(25)
@given(batches("fault", ns=N_FAULTS), st.integers(0, 2**32 - 1), st.floats(0, 1))
def test_reconstruct_any_order_never_raises(batch, seed, p_hidden):
    """Any order (rows of detections, of empty or non-finite rows, slots hidden at random):
    markers and curve finite where two slots hold detections, NaN and TOO_FEW where not."""
    spec, m, fs = batch
    n = spec.n_markers
    pts, truth, _, _ = stack(fs, m)
    rng = np.random.default_rng(seed)
    order = np.stack([rng.permutation(m)[:n] for _ in range(B)])
    order[rng.random((B, n)) < p_hidden] = -1
    order[0] = [list(truth[0]).index(k) for k in range(n)]  # the easy frame, truly ordered
    markers, curve, rec = jax.tree_util.tree_map(
        np.asarray, dlojax.reconstruct(pts.astype(np.float32), order, spec))
    finite = np.all(np.isfinite(pts), -1)
    observed = (order >= 0) & np.take_along_axis(finite, np.maximum(order, 0), 1)
    np.testing.assert_array_equal(rec.observed, observed)
    two = observed.sum(-1) >= 2
    np.testing.assert_array_equal(rec.ok, two)
    np.testing.assert_array_equal(rec.status, np.where(two, FrameStatus.OK, FrameStatus.TOO_FEW))
    assert np.all(np.isfinite(markers[two])) and np.all(np.isfinite(curve[two]))
    assert np.all(np.isnan(markers[~two])) and np.all(np.isnan(curve[~two]))
    # the easy frame, in its true order: the markers where the detections are
    err = np.linalg.norm(markers[0] - pts[0, order[0]], axis=-1)
    assert np.max(err) < 0.05 * spec.spacing, err


T_CI = 16
"""Frames of a recording in the default profile."""


@st.composite
def recordings(draw, ns=N_FAULTS, faulty=True):
    """(spec, m, frames): a cable turning and sliding slowly, each frame's rows shuffled,
    markers hidden at random, strays far away, faults in some frames (``faulty``)."""
    n, m = draw(_n_and_m(ns))
    spacing = draw(st.sampled_from([0.02, 0.05, 0.1]))
    t = draw(st.integers(1, 48)) if LONG else T_CI
    turn = draw(st.floats(0, min(np.pi, 0.6 * (n - 1))))
    pitch = draw(st.floats(0, np.pi / 2))
    w = turn / ((n - 1) * spacing)
    base = helix(n, spacing, w * np.cos(pitch), w * np.sin(pitch))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    base = base @ rotation(rng).T + rng.uniform(-1, 1, 3)
    axis = rotation(rng)[0]
    spin = draw(st.floats(0, 0.02))  # rad a frame
    slide = draw(st.floats(0, 0.05)) * spacing * rotation(rng)[1]  # a frame
    p_hide = draw(st.sampled_from([0.0, 0.1, 0.3]))
    noise = draw(st.sampled_from([0.0, 0.003, 0.01]))
    strays = far_strays(rng, base, draw(st.integers(0, n)), spacing)
    faults = draw(st.dictionaries(st.integers(0, t - 1), st.sampled_from(FAULTS),
                                  max_size=3 if faulty else 0))
    note(f"turn={turn:.3f} pitch={pitch:.3f} spin={spin:.4f} p_hide={p_hide} noise={noise} "
         f"strays={len(strays)} faults={faults}")
    fs = []
    centre = base.mean(0)
    for f in range(t):
        a = spin * f
        k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        rot = np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k
        mk = (base - centre) @ rot.T + centre + slide * f
        keep = [i for i in range(n) if rng.random() >= p_hide]
        pts = np.concatenate([mk[keep] + rng.normal(0, noise * spacing, (len(keep), 3)),
                              strays])
        truth = np.array(keep + [-1] * len(strays), int)
        if f in faults:
            pts, truth = _fault(faults[f], pts, truth, rng, spacing)
        perm = rng.permutation(len(pts))
        fs.append(Frame(pts[perm], truth[perm], mk[0], faults.get(f, "")))
    return DLOSpec(n, spacing), m, fs


@_settings(10)
@given(recordings(), st.booleans())
def test_track_flags_faults_and_never_raises(rec, anchored):
    spec, m, fs = rec
    n, t = spec.n_markers, len(fs)
    pts, truth, anchors, _ = stack(fs, m, b=t)
    tr = dlojax.track(pts.astype(np.float32), spec, F.default_params(spec),
                      anchor=_anchor_or_none(anchors, anchored))
    lab = jax.tree_util.tree_map(np.asarray, tr.labeling)
    check_labeling(lab, pts, n, anchored, tracked=True)
    assert tr.fresh.shape == (t,) and np.asarray(tr.fresh).dtype == np.bool_
    assert tr.positions.shape == (t, n, 3)


# --- shapes at the edges: one frame, no frame --------------------------------------------


@_settings(8)
@given(batches("fault", most=0, ns=(2,)), st.sampled_from(["float32", "float64"]))
def test_one_frame_without_a_batch_axis_is_the_batch_row(batch, dtype):
    """(M, 3) points: `label` gives B = 1, `estimate` and `reconstruct` no batch axis, and
    the frame's results are those it has in a batch."""
    spec, m, fs = batch
    pts, _, anchors, _ = stack(fs, m)
    params = F.default_params(spec)
    one = pts[0].astype(dtype)
    lab = jax.tree_util.tree_map(np.asarray, dlojax.label(one, spec, params, anchor=anchors[0]))
    assert lab.order.shape == (1, spec.n_markers) and lab.labels.shape == (1, m)
    check_labeling(lab, pts[:1], spec.n_markers, True)
    row = _label(pts, spec, anchors)
    for x, y in zip(lab, row, strict=True):
        np.testing.assert_array_equal(x[0], y[0])
    est = jax.tree_util.tree_map(np.asarray,
                                 dlojax.estimate(one, spec, params, anchor=anchors[0]))
    assert est.order.shape == (spec.n_markers,) and est.markers.shape == (spec.n_markers, 3)
    assert est.status.shape == () and est.markers.dtype == np.float32
    np.testing.assert_array_equal(est.order, lab.order[0])
    markers, curve, rec = dlojax.reconstruct(one, lab.order[0], spec)
    assert markers.shape == (spec.n_markers, 3) and curve.shape == (128, 3)
    np.testing.assert_array_equal(np.asarray(markers), est.markers)
    assert rec.status.shape == () and bool(rec.ok) == bool(np.all(np.isfinite(markers)))


SPEC2 = DLOSpec(2, 0.05)
"""The smallest cable, at the default profile's shapes (M = rows(2) = 8, B = T = 16)."""


def _line2(t=T_CI):
    """A two-marker recording standing still: rows 0 and 1 hold slots 0 and 1."""
    pts = np.full((t, rows(2), 3), np.nan, np.float32)
    pts[:, 0] = [0.1, 0.2, 0.3]
    pts[:, 1] = [0.15, 0.2, 0.3]
    return pts


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_an_empty_batch_reconstructs_and_tracks_to_empty_results(dtype):
    pts = np.zeros((0, rows(2), 3), dtype)
    markers, curve, rec = dlojax.reconstruct(pts, np.zeros((0, 2), np.int32), SPEC2)
    assert markers.shape == (0, 2, 3) and curve.shape == (0, 128, 3) and rec.ok.shape == (0,)
    tr = dlojax.track(np.zeros((0, T_CI, rows(2), 3), dtype), SPEC2)  # no recording
    assert tr.labeling.order.shape == (0, T_CI, 2) and tr.labeling.status.shape == (0, T_CI)
    # a recording without frames is refused as a shape, before any work (`track` takes
    # (T, M, 3) as one recording: its batch axis is R, not T)
    with pytest.raises(ValueError, match="at least one frame"):
        dlojax.track(pts, SPEC2)


@pytest.mark.parametrize("anchored", [True, False])
def test_an_empty_batch_is_labelled(anchored):
    pts = np.zeros((0, rows(2), 3), np.float32)
    lab = dlojax.label(pts, SPEC2, anchor=np.zeros(3) if anchored else None)
    assert lab.order.shape == (0, 2) and lab.status.shape == (0,)


def test_an_empty_batch_is_estimated():
    est = dlojax.estimate(np.zeros((0, rows(2), 3), np.float32), SPEC2, anchor=np.zeros(3))
    assert est.markers.shape == (0, 2, 3) and est.status.shape == (0,)


@pytest.mark.parametrize("what", ["a lone detection", "the whole cable"])
def test_detections_beyond_the_cable_s_reach_from_the_anchor_are_not_ok(what):
    """Shrunk from test_easy_and_clean_frames_are_labelled_right (N = 2, both markers
    hidden, one stray far from the clamp), and the same for a whole cable: each was ok
    at confidence 1 (a lone stray 4 cable lengths away at slot 0), where nothing judged
    the span from the anchor to the first seen slot against its arc."""
    pts = _line2()  # slot 0 at (0.1, 0.2, 0.3), slot 1 5 cm along x
    pts[3] = np.nan
    if what == "a lone detection":
        pts[3, 0] = [0.1, 0.4, 0.3]  # 20 cm from the anchor: 4 cable lengths
    else:
        pts[3, :2] = [[0.1, 0.4, 0.3], [0.15, 0.4, 0.3]]
    lab = _label(pts, SPEC2, np.tile([0.1, 0.2, 0.3], (B, 1)))
    assert lab.ok[0] and lab.ok[4]  # the frames of the cable where it is
    assert not lab.ok[3], (lab.status[3], lab.confidence[3], lab.order[3], lab.score[3])


def test_a_burst_read_a_slot_short_from_the_anchor_is_not_ok():
    """Shrunk from test_easy_and_clean_frames_are_labelled_right: N = 12 at 2 cm, a
    straight cable from the anchor, markers 1, 2, 3 and 7 hidden, 4 strays 30 cm away.
    The walk from the anchor's end reads the burst a slot short (a chord 4/3 of its arc
    is within the field's tail and slack); the walk from the far end corrects it, once
    the isolated strays no longer tie with the ends for the 8 starts."""
    n, s = 12, 0.02
    spec = DLOSpec(n, s)
    keep = [k for k in range(n) if k not in (1, 2, 3, 7)]
    strays = [[0.1, 0.3, 0.0], [0.1, -0.3, 0.0], [0.1, 0.0, 0.3], [0.1, 0.0, -0.3]]
    pts = np.full((B, rows(n), 3), np.nan)
    pts[:, :4] = strays
    pts[:, 4:4 + len(keep)] = [[k * s, 0.0, 0.0] for k in keep]
    truth = np.full(rows(n), -1)
    truth[4:4 + len(keep)] = keep
    lab = _label(pts, spec, np.zeros((B, 3)))
    assert not lab.ok[0] or np.array_equal(lab.labels[0], truth), (lab.confidence[0],
                                                                   lab.order[0])


def test_a_frame_with_a_non_finite_row_is_not_searched_wide():
    from dlojax.labeling import frame_in_doubt

    pts = _line2()
    pts[3, 2] = [0.2, np.nan, 0.3]  # a NaN in one coordinate: NON_FINITE
    lab = _label(pts, SPEC2, np.tile([0.1, 0.2, 0.3], (B, 1)))
    assert lab.status[3] == FrameStatus.NON_FINITE
    one = jax.tree_util.tree_map(lambda x: x[3], lab)
    assert not bool(frame_in_doubt(pts[3], one, SPEC2, F.default_params(SPEC2)))


def test_strays_in_the_first_rows_do_not_hide_the_cable():
    """Shrunk from test_labels_follow_the_rows_under_permutation (long profile): 8
    isolated strays before the cable in the rows, which tied with its ends when every
    isolated detection scored as an end, took all 8 starts (the lowest rows among ties)."""
    n, s = 5, 0.05
    line = np.stack([np.arange(n) * s + 0.3, np.full(n, 0.2), np.full(n, 0.1)], -1)
    ang = np.arange(8) * np.pi / 4  # 8 strays 40 cm from the cable, 30 cm apart
    ring = line[2] + 0.4 * np.stack([np.zeros(8), np.cos(ang), np.sin(ang)], -1)
    pts = np.full((B, rows(n), 3), np.nan)
    pts[0, :13] = np.concatenate([line, ring])  # the cable first: ok, right
    pts[1, :13] = np.concatenate([ring, line])  # the strays first
    lab = _label(pts, DLOSpec(n, s))
    assert lab.ok[0] and list(lab.order[0]) == [0, 1, 2, 3, 4]
    assert lab.ok[1] and list(lab.order[1]) == [8, 9, 10, 11, 12], (lab.status[1],
                                                                  lab.order[1])


def test_track_gives_no_detection_two_slots():
    """A state whose five slots lie alternately at two points a spacing apart (a
    cable folded on itself), then frames that see just those two points: more clashes
    than the association resolves, and still no detection in two slots, and no such
    frame ok. (Found in the long profile on a natural recording: N = 35, no anchor, 45
    frames, an exact duplicate detection the frame before.)"""
    from dlojax.tracking import start_state

    spec = DLOSpec(5, 0.05)
    a, b = [0.1, 0.2, 0.3], [0.15, 0.2, 0.3]
    first = np.full((rows(5), 3), np.nan, np.float32)
    first[:2] = [a, b]
    state = start_state(first, np.array([0, 1, 0, 1, 0], np.int32), spec)
    pts = np.full((T_CI, rows(5), 3), np.nan, np.float32)
    pts[:, :2] = [a, b]
    tr = dlojax.track(pts, spec, F.default_params(spec), state=state)
    order = np.asarray(tr.labeling.order)
    for o in order:
        seen = o[o >= 0]
        assert len(set(seen.tolist())) == len(seen), order[:2]
    check_labeling(jax.tree_util.tree_map(np.asarray, tr.labeling), pts, 5, False,
                   tracked=True)


def test_track_flags_a_row_with_a_nan_coordinate_as_label_does():
    pts = _line2()
    pts[3, 2] = [0.2, np.nan, 0.3]
    tr = dlojax.track(pts, SPEC2, F.default_params(SPEC2))
    lab = _label(pts, SPEC2)
    assert lab.status[3] == FrameStatus.NON_FINITE
    assert int(tr.labeling.status[3]) == FrameStatus.NON_FINITE


@pytest.mark.parametrize("fault", ["too_few", "inf"])
def test_track_clears_the_order_of_the_frames_it_flags(fault):
    pts = _line2()
    if fault == "too_few":
        pts[3, 1] = np.nan  # one detection, no anchor
    else:
        pts[3, 2] = [0.2, np.inf, 0.3]
    tr = dlojax.track(pts, SPEC2, F.default_params(SPEC2))
    status = int(tr.labeling.status[3])
    assert status == (FrameStatus.TOO_FEW if fault == "too_few" else FrameStatus.NON_FINITE)
    np.testing.assert_array_equal(np.asarray(tr.labeling.order[3]), -1)


@_settings(10)
@given(recordings(faulty=False))
def test_track_follows_a_clean_recording(rec):
    """Nothing lost over time: with the anchor, every frame of a slowly moving cable that
    `track` labels ok is labelled right."""
    spec, m, fs = rec
    pts, truth, anchors, _ = stack(fs, m, b=len(fs))
    tr = dlojax.track(pts.astype(np.float32), spec, F.default_params(spec), anchor=anchors)
    lab = jax.tree_util.tree_map(np.asarray, tr.labeling)
    check_labeling(lab, pts, spec.n_markers, True, tracked=True)
    assert lab.ok[0] or not np.all(np.isin(np.arange(spec.n_markers), truth[0]))
    for i in np.flatnonzero(lab.ok):
        np.testing.assert_array_equal(lab.labels[i], truth[i], err_msg=f"frame {i}")
