"""Aspect-ratio policy of mobilewam.frames (stretch | letterbox | crop) and decoding at reduced DCT scale when the
pixels kept are fewer than the image has: the same pixels as decoding at full size where libjpeg's scaled IDCT is
exact enough, never an upscale."""
import cv2
import numpy as np
import pytest

from mobilewam.frames import decode_compressed, decode_jpeg, decode_size, fit, fit_box, resize


def photo(hw, seed=0):
    r = np.random.default_rng(seed)
    small = r.integers(0, 256, (hw[0] // 8, hw[1] // 8, 3), dtype=np.uint8)
    return cv2.GaussianBlur(cv2.resize(small, (hw[1], hw[0]), interpolation=cv2.INTER_CUBIC), (5, 5), 2)


def test_fit_policies():
    img = photo((240, 424))
    np.testing.assert_array_equal(fit(img, (96, 80), "stretch"), resize(img, (96, 80)))
    lb = fit(img, (96, 80), "letterbox")
    (_, _, _, _), (y0, y1, x0, x1) = fit_box((240, 424), (96, 80), "letterbox")
    assert (x0, x1) == (0, 80) and y1 - y0 == 45 and lb[:y0].max() == 0 and lb[y1:].max() == 0
    np.testing.assert_array_equal(lb[y0:y1], resize(img, (45, 80)))
    (sy0, sy1, sx0, sx1), _ = fit_box((240, 424), (96, 80), "crop")
    assert (sy0, sy1) == (0, 240) and sx1 - sx0 == 200 and sx0 == 112
    np.testing.assert_array_equal(fit(img, (96, 80), "crop"), resize(img[:, 112:312], (96, 80)))
    dst = np.full((96, 160, 3), 7, np.uint8)
    fit(img, (96, 80), "letterbox", dst[:, 80:])
    assert (dst[:, :80] == 7).all() and dst[:, 80:][:y0].max() == 0  # only its own half written
    with pytest.raises(ValueError, match="aspect must be one of"):
        fit_box((2, 2), (2, 2), "zoom")


@pytest.mark.parametrize("aspect, scale", [("stretch", 1), ("letterbox", 2), ("crop", 1)])
def test_reduced_decode_only_where_the_kept_pixels_allow(aspect, scale):
    img = photo((480, 640), 1)
    jpg = bytes(cv2.imencode(".jpg", img[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 90])[1])
    half = (384, 320)  # the paper's composite half
    need = decode_size((480, 640), half, aspect)
    assert decode_jpeg(jpg, min_hw=need).shape[0] == 480 // scale
    out = decode_compressed(jpg, "jpeg", out_hw=half, aspect=aspect)
    want = fit(decode_jpeg(jpg, min_hw=need), half, aspect)  # the reduced decode, then the same fit
    np.testing.assert_array_equal(out, want)
    full = fit(decode_jpeg(jpg), half, aspect)  # vs decoding at full size: within a grey level or two
    assert np.abs(out.astype(int) - full).mean() < 2.0
