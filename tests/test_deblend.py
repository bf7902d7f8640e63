"""Deblending of merged particle images (:mod:`plenoptrack.locate.deblend`) on synthetic
views with known discs.

The views are rendered independently of the fitted model: opaque discs by exact-ish area
coverage (16 x 16 sub-samples per pixel), blurred with a Gaussian (the view's
sub-aperture defocus), on a background of 1 with Gaussian noise, as a backlit frame
normalised by its white image.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from plenoptrack.locate.deblend import deblend_candidates, deblend_regions, fit_discs
from plenoptrack.locate.segment import segment_views

STEP_MM = 0.05  # microlens-plane size of a view pixel
MM_PER_PX = 0.1  # object-space size of a view pixel


@dataclass
class FakeViews:
    """The parts of :class:`plenoptrack.lightfield.Views` that segmentation uses."""

    images: np.ndarray

    @property
    def uv_mm(self) -> np.ndarray:
        return np.zeros((self.images.shape[0], 2))

    @property
    def step_mm(self) -> float:
        return STEP_MM

    def st_of_pixel(self, row, col):
        return np.asarray(col, float) * STEP_MM, np.asarray(row, float) * STEP_MM


def render_discs(shape, discs, blur_px=0.8, noise=0.01, seed=0) -> np.ndarray:
    """1 - (union of opaque discs), area-sampled and blurred, plus noise. ``discs``:
    rows of (row, col, radius) in pixels."""
    sub = 16
    rr = (np.arange(shape[0] * sub) + 0.5) / sub - 0.5
    cc = (np.arange(shape[1] * sub) + 0.5) / sub - 0.5
    R, C = np.meshgrid(rr, cc, indexing="ij")
    cover = np.zeros(R.shape, dtype=bool)
    for r0, c0, rad in discs:
        cover |= (R - r0) ** 2 + (C - c0) ** 2 <= rad ** 2
    img = 1.0 - cover.reshape(shape[0], sub, shape[1], sub).mean(axis=(1, 3))
    img = gaussian_filter(img, blur_px, mode="nearest")
    return img + np.random.default_rng(seed).normal(0, noise, shape)


def count_fits(monkeypatch) -> list[int]:
    """The disc counts of every ``fit_discs`` call the deblending makes from now on."""
    import plenoptrack.locate.deblend as deblend

    counts: list[int] = []
    fit = deblend.fit_discs

    def counted(rc, x, w, p0, k, **kw):
        counts.append(k)
        return fit(rc, x, w, p0, k, **kw)

    monkeypatch.setattr(deblend, "fit_discs", counted)
    return counts


def test_fit_discs_two_overlapping():
    """Two discs overlapping by 40 % of the sum of their radii: the fit recovers both
    centres to 0.1 px and radii to 0.15 px from a start 1 px off."""
    truth = np.array([[20.0, 18.3, 5.0], [22.5, 25.1, 4.0]])
    img = render_discs((42, 44), truth, blur_px=0.9, noise=0.01, seed=1)
    rr, cc = np.mgrid[0:42, 0:44]
    rc = np.stack([rr.ravel(), cc.ravel()], axis=1)[None].astype(float)
    x = (1.0 - img).ravel()[None]
    w = np.ones_like(x)
    p0 = np.array([[21.0, 17.5, 4.0, 0.8, 21.7, 26.0, 5.0, 0.8, 0.9, 0.0]])
    p, sse = fit_discs(rc, x, w, p0, 2)
    got = p[0, [0, 1, 2, 4, 5, 6]].reshape(2, 3)
    np.testing.assert_allclose(got[:, :2], truth[:, :2], atol=0.1)
    np.testing.assert_allclose(got[:, 2], truth[:, 2], atol=0.15)
    assert sse[0] < 3 * x.size * 0.01 ** 2  # residual at the noise level


@pytest.fixture(scope="module")
def scene():
    """Three views, each with 6 isolated discs, 5 overlapping pairs and one triple."""
    rng = np.random.default_rng(5)
    views, truth = [], []
    for m in range(3):
        discs, groups = [], []
        for k in range(12):
            r0, c0 = 30 + 60 * (k // 4), 30 + 60 * (k % 4)
            ra = rng.uniform(3.5, 6.0)
            if k < 6:
                g = [(r0, c0, ra)]
            elif k < 11:
                rb = rng.uniform(3.5, 6.0)
                sep = rng.uniform(0.55, 0.8) * (ra + rb)
                ang = rng.uniform(0, np.pi)
                g = [(r0, c0, ra), (r0 + sep * np.sin(ang), c0 + sep * np.cos(ang), rb)]
            else:
                g = [(r0, c0, 5.0), (r0 + 7.0, c0 + 2.0, 4.5), (r0 + 2.0, c0 + 8.0, 4.0)]
            g = [(r + rng.uniform(-0.5, 0.5), c + rng.uniform(-0.5, 0.5), q) for r, c, q in g]
            discs += g
            groups.append(g)
        views.append(render_discs((180, 240), discs, blur_px=rng.uniform(0.6, 1.2),
                                  noise=0.015, seed=10 + m))
        truth.append(groups)
    return FakeViews(np.stack(views)), truth


def test_deblend_splits_merged_regions_only(scene):
    views, truth = scene
    seg = segment_views(views, mm_per_px=MM_PER_PX, split_merged=True, radii_mm=(0.1, 1.0))
    cand = deblend_candidates(seg)
    out = deblend_regions(seg, views, cand, radii_mm=(0.1, 1.0))
    assert out["deblended"].all()
    for m, groups in enumerate(truth):
        got = out[out["view"] == m]
        pos = got[["row", "col"]].to_numpy()
        for g in groups:
            g = np.array(g)
            near = np.hypot(pos[:, None, 0] - g[None, :, 0], pos[:, None, 1] - g[None, :, 1])
            if len(g) == 1:
                # an isolated disc is never split
                assert not (near[:, 0] < g[0, 2]).any(), (m, g, got)
                continue
            # every disc of a merged group is found, at its centre
            d = near.min(axis=0) if len(pos) else np.full(len(g), np.inf)
            assert (d < 0.3).all(), (m, g, d)
            # ... with its radius
            k = near.argmin(axis=0)
            np.testing.assert_allclose(got["radius_mm"].to_numpy()[k] / MM_PER_PX, g[:, 2],
                                       atol=0.3)
            assert set(got["n_components"].to_numpy()[k]) == {len(g)}


def test_deblend_continues_from_given_discs(scene, monkeypatch):
    """``start``: the regions' discs of an earlier fit are refined and only more discs are
    tried (no fit of fewer discs is made). Started from two of the three discs of each
    view's triple, the third is found again and all three sit at their true centres;
    started from their two discs, the pairs stay two. A start with as many discs as
    allowed is refused."""

    views, truth = scene
    seg = segment_views(views, mm_per_px=MM_PER_PX, split_merged=True, radii_mm=(0.1, 1.0))
    full = deblend_regions(seg, views, deblend_candidates(seg), radii_mm=(0.1, 1.0))
    full = full.sort_values(["region"], kind="stable", ignore_index=True)
    labels, first = np.unique(full["region"].to_numpy(), return_index=True)
    n = full["n_components"].to_numpy()[first]
    assert sorted(set(n)) == [2, 3]
    disc = np.column_stack([full["row"], full["col"], full["radius_mm"] / MM_PER_PX])
    start = np.stack([disc[f:f + 2].ravel() for f in first])  # two discs of each
    counts = count_fits(monkeypatch)
    out = deblend_regions(seg, views, labels, radii_mm=(0.1, 1.0), max_components=3,
                          start=start)
    assert set(counts) == {2, 3}
    for m, groups in enumerate(truth):
        got = out[out["view"] == m]
        pos = got[["row", "col"]].to_numpy()
        for g in groups[6:]:
            g = np.array(g)
            near = np.hypot(pos[:, None, 0] - g[None, :, 0], pos[:, None, 1] - g[None, :, 1])
            assert (near.min(axis=0) < 0.3).all(), (m, g, near.min(axis=0))
            assert set(got["n_components"].to_numpy()[near.argmin(axis=0)]) == {len(g)}
    with pytest.raises(ValueError, match="start"):
        deblend_regions(seg, views, labels, max_components=2, start=start)


def test_deblend_nothing_to_do(scene):
    """No candidates (or a segmentation without regions) gives an empty table with the
    columns of a particle-image table."""
    views, _ = scene
    seg = segment_views(views, mm_per_px=MM_PER_PX)
    out = deblend_regions(seg, views, np.zeros(0, dtype=np.int64))
    assert len(out) == 0 and {"view", "s_mm", "t_mm", "region", "deblended"} <= set(out)


def test_deblend_stops_when_disc_counts_keep_failing(monkeypatch):
    """Squares, which no union of discs fits to the noise: after two and three discs,
    four are tried (three rejected), then no more (three and four rejected in a row),
    and no square is split."""

    img = np.ones((120, 160))
    for k in range(6):
        r0, c0 = 20 + 40 * (k // 3), 25 + 50 * (k % 3)
        img[r0 - 6:r0 + 6, c0 - 6:c0 + 6] = 0.0
    img = gaussian_filter(img, 0.8) + np.random.default_rng(0).normal(0, 0.005, img.shape)
    views = FakeViews(img[None])
    seg = segment_views(views, mm_per_px=MM_PER_PX, radii_mm=(0.1, 1.0))
    tried = count_fits(monkeypatch)
    labels = np.arange(1, len(seg.regions) + 1)
    out = deblend_regions(seg, views, labels, radii_mm=(0.1, 1.0), max_components=6)
    assert len(labels) == 6 and len(out) == 0
    assert tried == [1, 2, 3, 4]


def test_small_single_images_are_no_candidates_small_pairs_are(monkeypatch):
    """Particle images of 1.6-2.2 px radius at random sub-pixel positions: their pixels
    alone put their polar moment at 1.05-1.3, above the limits meant for larger regions,
    so that 19 of these 48 were deblending candidates (none of them splits). Held to the
    floor a digitised disc of their area reaches, none is; two such images overlapping
    (centres 2.5-3 px apart) still are."""
    from plenoptrack.locate import deblend

    rng = np.random.default_rng(5)
    singles, pairs = [], []
    for k in range(48):
        r0, c0 = 8 + 16 * (k // 8) + rng.uniform(0, 1), 8 + 16 * (k % 8) + rng.uniform(0, 1)
        singles.append((r0, c0, rng.uniform(1.6, 2.2)))
    for k in range(12):
        r0, c0 = 110 + 16 * (k // 6) + rng.uniform(0, 1), 8 + 20 * (k % 6) + rng.uniform(0, 1)
        rad, d, a = rng.uniform(1.6, 2.2), rng.uniform(2.5, 3.0), rng.uniform(0, np.pi)
        pairs.append([(r0, c0, rad), (r0 + d * np.sin(a), c0 + d * np.cos(a), rad)])
    discs = singles + [d for p in pairs for d in p]
    img = render_discs((140, 130), discs, blur_px=0.6, noise=0.01, seed=2)
    views = FakeViews(img[None])
    seg = segment_views(views, mm_per_px=MM_PER_PX, radii_mm=(0.05, 1.0), split_merged=False)
    cand = deblend_candidates(seg, min_area_px=4)
    reg = seg.regions
    rc = np.column_stack([reg.row_binary, reg.col_binary])
    single_lab = [1 + int(np.argmin(np.hypot(*(rc - (r, c)).T))) for r, c, _ in singles]
    pair_lab = [1 + int(np.argmin(np.hypot(*(rc - np.mean(p, axis=0)[:2]).T))) for p in pairs]
    assert len(set(single_lab)) == len(singles) and len(set(pair_lab)) == len(pairs)
    assert not np.isin(single_lab, cand).any()
    assert np.isin(pair_lab, cand).all()
    # without the floor (a region of this size held to the limits alone), many are
    monkeypatch.setattr(deblend, "DIGITISED_POLAR", 0.0)
    assert np.isin(single_lab, deblend_candidates(seg, min_area_px=4)).sum() >= 15
