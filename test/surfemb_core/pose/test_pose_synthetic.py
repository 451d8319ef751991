"""The oracle crop's occluder and mask options (``surfemb_core.pose.synthetic``)."""

from pathlib import Path

import numpy as np
import pytest

import surfemb_core
from surfemb_core.objects.model import load_bop_models
from surfemb_core.objects.sampling import even_surface_samples
from surfemb_core.pose.synthetic import fourier_key_fn, make_oracle_crop

ASSETS = Path(surfemb_core.__file__).parent / "assets" / "objects"


@pytest.fixture(scope="module")
def mug_samples():
    obj = load_bop_models(ASSETS)[1]
    return obj, even_surface_samples(obj, 4_000)


def _crop(mug_samples, **kw):
    obj, ss = mug_samples
    return make_oracle_crop(
        np.random.default_rng(3), ss.points, ss.normals, obj.diameter, fourier_key_fn(12),
        obj.normalize, res=96, **kw,
    )  # fmt: skip


def test_band_visible_is_the_visible_mask(mug_samples):
    """A real occluder: the mask says background on its rows, where the confident-mask band
    still says object; the queries and the ground truth are the same."""
    conf = _crop(mug_samples, band=0.3, band_noise=5.0)
    seen = _crop(mug_samples, band=0.3, band_noise=5.0, band_visible=True)
    np.testing.assert_array_equal(conf.obs.queries, seen.obs.queries)
    np.testing.assert_array_equal(conf.mask, seen.mask)
    assert np.all((conf.obs.mask_logits > 0) == conf.mask)
    hidden = conf.mask & (seen.obs.mask_logits < 0)
    assert hidden.any()
    rows = np.nonzero(hidden.any(axis=1))[0]
    # the hidden pixels are exactly the object's pixels in a band of consecutive rows
    assert np.array_equal(rows, np.arange(rows[0], rows[-1] + 1))
    np.testing.assert_array_equal(hidden[rows], conf.mask[rows])
    assert np.all((seen.obs.mask_logits > 0) == (conf.mask & ~hidden))


def test_mask_blur_softens_only_the_border(mug_samples):
    sharp = _crop(mug_samples, band=0.0)
    soft = _crop(mug_samples, band=0.0, mask_blur=1.5)
    m = sharp.mask
    assert set(np.unique(sharp.obs.mask_logits)) == {-6.0, 6.0}
    # deep inside and far outside unchanged; at the border strictly between the two levels
    inner = ~_dilate(~m, 8)
    outer = ~_dilate(m, 8)
    np.testing.assert_allclose(soft.obs.mask_logits[inner], 6.0, atol=1e-3)
    np.testing.assert_allclose(soft.obs.mask_logits[outer], -6.0, atol=1e-3)
    border = m & ~_erode(m)
    assert np.all(np.abs(soft.obs.mask_logits[border]) < 6.0 - 1e-3)
    # the 0-level set stays at the silhouette: signs agree except within two pixels of it
    # (a thin part of the point-rendered mask may lose a pixel)
    far = ~(_dilate(m, 2) & _dilate(~m, 2))
    assert np.all((soft.obs.mask_logits[far] > 0) == m[far])


def _dilate(m: np.ndarray, r: int) -> np.ndarray:
    out = m.copy()
    for _ in range(r):
        out = out | np.roll(out, 1, 0) | np.roll(out, -1, 0) | np.roll(out, 1, 1) | np.roll(
            out, -1, 1
        )
    return out


def _erode(m: np.ndarray) -> np.ndarray:
    return ~_dilate(~m, 1)


@pytest.mark.parametrize("offset", [2.0, -2.0, 1.0])
def test_mask_offset_dilates_or_erodes_by_euclidean_distance(mug_samples, offset):
    """``mask_offset_px``: brute force over pixel centres. Dilated: object where some
    silhouette pixel is within the offset; eroded: object where every background pixel is
    farther. The queries and the true silhouette are those of the exact mask."""
    exact = _crop(mug_samples, band=0.0)
    off = _crop(mug_samples, band=0.0, mask_offset_px=offset)
    np.testing.assert_array_equal(exact.obs.queries, off.obs.queries)
    np.testing.assert_array_equal(exact.mask, off.mask)
    m = exact.mask
    src = np.stack(np.nonzero(m if offset > 0 else ~m), axis=1)
    got = off.obs.mask_logits > 0
    near = _dilate(m, 4) & _dilate(~m, 4)  # every pixel within 4 px of the silhouette
    assert near.sum() > 100
    for y, x in zip(*np.nonzero(near)):
        d = np.hypot(src[:, 0] - y, src[:, 1] - x).min()
        want = d <= offset if offset > 0 else d > -offset
        assert got[y, x] == want, (y, x, d)
    assert (got.sum() > m.sum()) == (offset > 0)


def test_mask_smoothing_is_an_opening_then_a_closing_by_a_disk(mug_samples):
    """``smooth_mask`` equals SciPy's binary opening then closing with a disk (pixel centres
    within the radius) on a shape with a thin bar, a narrow notch and a hole, away from the
    border; ``mask_smooth_px`` applies it to the mask logits alone."""
    import scipy.ndimage

    from surfemb_core.pose.synthetic import smooth_mask

    yy, xx = np.mgrid[0:64, 0:64]
    m = np.hypot(yy - 32, xx - 28) <= 14
    m[30:33, 40:56] = True  # a bar 3 px thick: opened away
    m[31:33, 14:24] = False  # a notch 2 px wide: closed
    m[20:22, 26:28] = False  # a hole: filled
    yd, xd = np.mgrid[-3:4, -3:4]
    disk = np.hypot(yd, xd) <= 3.0
    want = scipy.ndimage.binary_closing(scipy.ndimage.binary_opening(m, disk), disk)
    got = smooth_mask(m, 3.0)
    np.testing.assert_array_equal(got, want)
    assert not got[31, 50] and got[31, 18] and got[21, 27]
    assert not smooth_mask(np.zeros((8, 8), bool), 3.0).any()
    exact = _crop(mug_samples, band=0.0)
    smooth = _crop(mug_samples, band=0.0, mask_smooth_px=3.0)
    np.testing.assert_array_equal(exact.obs.queries, smooth.obs.queries)
    np.testing.assert_array_equal(exact.mask, smooth.mask)
    np.testing.assert_array_equal(smooth.obs.mask_logits > 0, smooth_mask(exact.mask, 3.0))
