"""The spacing check names the gaps whose chord disagrees with the spacing, and no other."""

import numpy as np
import pytest

from dlojax.diagnose import SpacingCheck, gap_ratios

N, B = 12, 300
SPACING = 0.08


def frames(gap_error, seed=0, noise=2.5e-4, radius=(0.5, 3.0)):
    """Markers on planar circular arcs of random radius, gaps ``SPACING (1 + gap_error)``:
    points (B, N, 3) in slot order, order (B, N) the identity."""
    rng = np.random.default_rng(seed)
    s = np.concatenate([[0.0], np.cumsum(SPACING * (1.0 + np.asarray(gap_error)))])
    r = rng.uniform(*radius, (B, 1))
    phi = s[None] / r
    pts = np.stack([r * np.sin(phi), r * (1 - np.cos(phi)), np.zeros_like(phi)], -1)
    pts = pts + rng.normal(scale=noise, size=pts.shape)
    return pts, np.tile(np.arange(N), (B, 1))


def test_gap_ratios_against_the_chords():
    pts, order = frames(np.zeros(N - 1))
    order[0, 3] = -1
    r = gap_ratios(pts, order, SPACING)
    assert r.shape == (B, N - 1)
    assert np.isnan(r[0, 2]) and np.isnan(r[0, 3]) and np.isfinite(r[0, 4])
    want = np.linalg.norm(pts[1, 5] - pts[1, 4]) / SPACING
    np.testing.assert_allclose(r[1, 4], want)


def test_right_spacing_reports_nothing():
    check = SpacingCheck(N, SPACING)
    check.add(*frames(np.zeros(N - 1)))
    assert check.findings() == [] and check.messages() == []


def test_names_exactly_the_gaps_that_disagree():
    err = np.zeros(N - 1)
    err[3], err[8] = -0.13, 0.10
    rng = np.random.default_rng(3)
    err += rng.uniform(-0.02, 0.02, N - 1) * (err == 0)  # the rest within 2 %
    check = SpacingCheck(N, SPACING)
    check.add(*frames(err))
    found = {f.gap: f for f in check.findings()}
    assert set(found) == {3, 8}
    assert found[3].deviation == pytest.approx(-0.13, abs=0.01)
    assert found[8].deviation == pytest.approx(0.10, abs=0.01)
    assert found[3].share > 0.95 and found[3].frames == B
    lines = check.messages()
    assert "gap 3 (slots 3-4) is 1" in lines[0] and "% short of the spacing" in lines[0]
    assert "gap 8 (slots 8-9) is 1" in lines[1] and "% longer than the spacing" in lines[1]
    assert "--spacing one arc length per gap" in lines[-1]


def test_a_spacing_too_short_for_the_whole_cable():
    check = SpacingCheck(N, SPACING)
    check.add(*frames(np.full(N - 1, 0.08)))
    found = check.findings()
    assert [f.gap for f in found] == [-1]
    assert found[0].deviation == pytest.approx(0.08, abs=0.01)
    assert "all gaps" in check.messages()[0]


def test_chunks_and_masks():
    err = np.zeros(N - 1)
    err[5] = -0.12
    pts, order = frames(err)
    whole = SpacingCheck(N, SPACING)
    whole.add(pts, order)
    parts = SpacingCheck(N, SPACING)
    for a in range(0, B, 70):
        parts.add(pts[a:a + 70], order[a:a + 70])
    np.testing.assert_array_equal(parts.counts, whole.counts)
    # frames not ok are left out; a gap seen too rarely is not judged
    masked = SpacingCheck(N, SPACING)
    masked.add(pts, order, ok=np.arange(B) < 10)
    assert masked.counts.sum() == 10 * (N - 1) and masked.findings() == []
    hidden = order.copy()
    hidden[:, 6] = -1
    h = SpacingCheck(N, SPACING)
    h.add(pts, hidden)
    assert h.counts[5].sum() == 0 and h.counts[6].sum() == 0
    assert [f.gap for f in h.findings()] == []
