"""mobilewam.frames: decoding (JPEG, PNG, raw encodings), corrupt-JPEG detection, resize and composite."""
import cv2
import numpy as np
import pytest

from mobilewam.frames import (FrameError, composite, composite_many, decode_compressed, decode_jpeg, decode_raw,
                             jpeg_info, resize, temporal_outliers, thumbnail)


def scene(seed: int, hw=(120, 160)) -> np.ndarray:
    """A smooth RGB image (what cameras see), different per seed."""
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (hw[0] // 8, hw[1] // 8, 3), dtype=np.uint8)
    return cv2.GaussianBlur(cv2.resize(small, (hw[1], hw[0]), interpolation=cv2.INTER_CUBIC), (5, 5), 2)


def jpeg(img_rgb: np.ndarray, *params) -> bytes:
    ok, buf = cv2.imencode(".jpg", img_rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 90, *params])
    assert ok
    return bytes(buf)


def entropy_start(b: bytes) -> int:
    i = b.find(b"\xff\xda")
    return i + 2 + int.from_bytes(b[i + 2:i + 4], "big")


def test_decode_jpeg_rgb_order_and_reduced():
    img = np.zeros((64, 96, 3), np.uint8)
    img[..., 0] = 220  # red
    out = decode_jpeg(jpeg(img))
    assert out.shape == (64, 96, 3) and out.dtype == np.uint8
    assert out[..., 0].mean() > 200 and out[..., 2].mean() < 20
    assert decode_jpeg(jpeg(img), min_hw=(30, 40)).shape == (32, 48, 3)  # libjpeg 1/2 scale
    assert decode_jpeg(jpeg(img), min_hw=(40, 40)).shape == (64, 96, 3)  # 1/2 would be too small
    assert decode_compressed(jpeg(img), "rgb8; jpeg compressed bgr8").shape == (64, 96, 3)
    png = bytes(cv2.imencode(".png", img[:, :, ::-1])[1])
    np.testing.assert_array_equal(decode_compressed(png, "png"), img)
    with pytest.raises(FrameError, match="unsupported CompressedImage format"):
        decode_compressed(jpeg(img), "theora")


@pytest.mark.parametrize("params", [(), (cv2.IMWRITE_JPEG_PROGRESSIVE, 1), (cv2.IMWRITE_JPEG_RST_INTERVAL, 3)])
def test_clean_jpegs_are_never_flagged(params):
    for seed in range(25):
        img = scene(seed)
        b = jpeg(img, *params)
        assert jpeg_info(b)["width"] == 160
        assert np.abs(decode_jpeg(b).astype(int) - img).mean() < 4
    grey = cv2.cvtColor(scene(1), cv2.COLOR_RGB2GRAY)
    assert decode_jpeg(bytes(cv2.imencode(".jpg", grey)[1])).shape == (120, 160, 3)


def test_undecodable_and_truncated_jpegs_name_the_source():
    b = jpeg(scene(0))
    cases = {"truncated": b[: len(b) // 2], "garbage": bytes(np.random.default_rng(0).integers(0, 256, 3000,
                                                                                                  dtype=np.uint8)),
             "empty": b"", "no EOI": b[:-2], "junk after EOI": b + b"tail", "header only": b[: entropy_start(b)]}
    for name, data in cases.items():
        with pytest.raises(FrameError) as e:
            decode_jpeg(data, where="run1.bag:/head/image t=3.2")
        assert str(e.value).startswith("run1.bag:/head/image t=3.2: "), name
    assert decode_jpeg(b + b"\x00\x00").shape == (120, 160, 3)  # zero padding after EOI is legal


@pytest.mark.parametrize("params", [(), (cv2.IMWRITE_JPEG_RST_INTERVAL, 4)])
def test_bit_flipped_jpegs_are_detected(params):
    rng = np.random.default_rng(1)
    detected = {4: 0, 32: 0}
    trials = 60
    for flips in detected:
        for k in range(trials):
            b = jpeg(scene(k % 7), *params)
            start = entropy_start(b)
            d = bytearray(b)
            for _ in range(flips):
                d[rng.integers(start, len(b) - 2)] ^= 1 << int(rng.integers(8))
            try:
                decode_jpeg(bytes(d))
            except FrameError:
                detected[flips] += 1
    # 32 flipped bits: always caught (structure or libjpeg's warnings); 4 bits: most (some are valid JPEGs)
    assert detected[32] == trials, detected
    assert detected[4] >= 0.6 * trials, detected


def test_temporal_outliers_flag_garbage_frames():
    frames = [scene(0, (64, 64))]
    for t in range(1, 12):  # a slowly panning camera
        frames.append(np.roll(frames[0], t, axis=1))
    frames[6] = scene(99, (64, 64))
    bad = temporal_outliers(np.stack([thumbnail(f) for f in frames]))
    assert bad.tolist() == [i == 6 for i in range(12)]


def test_decode_raw_encodings_and_errors():
    img = scene(3, (10, 12))
    np.testing.assert_array_equal(decode_raw(10, 12, "rgb8", 36, img.tobytes()), img)
    padded = np.zeros((10, 40), np.uint8)
    padded[:, :36] = img[:, :, ::-1].reshape(10, 36)
    np.testing.assert_array_equal(decode_raw(10, 12, "bgr8", 40, padded.tobytes()), img)
    mono = img[:, :, 1].copy()
    np.testing.assert_array_equal(decode_raw(10, 12, "mono8", 12, mono.tobytes())[..., 2], mono)
    m16 = (mono.astype(np.uint16) << 8).astype(">u2")
    np.testing.assert_array_equal(decode_raw(10, 12, "mono16", 24, m16.tobytes(), 1)[..., 0], mono)
    with pytest.raises(FrameError, match="cam.bag: raw Image data has 359 bytes"):
        decode_raw(10, 12, "rgb8", 36, img.tobytes()[:-1], where="cam.bag")
    with pytest.raises(FrameError, match="unsupported raw Image encoding 'bayer_rggb8'"):
        decode_raw(10, 12, "bayer_rggb8", 12, mono.tobytes())


def test_composite_side_by_side():
    head, wrist = scene(4, (96, 128)), scene(5, (480, 640))
    out = composite(head, wrist, (64, 128))
    assert out.shape == (64, 128, 3) and out.dtype == np.uint8
    np.testing.assert_array_equal(out[:, :64], resize(head, (64, 64)))
    np.testing.assert_array_equal(out[:, 64:], resize(wrist, (64, 64)))
    assert composite(head, wrist).shape == (384, 640, 3)
    assert composite_many(np.stack([head] * 2), np.stack([head] * 2), (32, 64)).shape == (2, 32, 64, 3)
    with pytest.raises(ValueError, match="W even"):
        composite(head, wrist, (64, 127))
    with pytest.raises(ValueError, match="wrist image must be"):
        composite(head, wrist.astype(np.float32), (64, 128))


def _seg(marker: int, payload: bytes) -> bytes:
    return b"\xff" + bytes([marker]) + (len(payload) + 2).to_bytes(2, "big") + payload


def test_jpegs_of_very_many_scans_or_segments_are_refused_unread():
    """A 64x64 header followed by thousands of empty scans (a request that once held a server's decode threads
    for minutes: every scan re-read the rest of the buffer) is refused by the structure walk, as is a flood of
    comment segments; a real progressive JPEG (~10 scans) still passes."""
    head = b"\xff\xd8" + _seg(0xDB, b"\x00" + b"\x01" * 64) + \
        _seg(0xC0, bytes([8]) + (64).to_bytes(2, "big") * 2 + bytes([1, 1, 0x11, 0])) + \
        _seg(0xC4, bytes([0, 1] + [0] * 15 + [0]))
    scans = head + _seg(0xDA, bytes([1, 1, 0x00, 0, 63, 0])) * 2000 + b"\xff\xd9"
    with pytest.raises(FrameError, match="more than 256 scans"):
        jpeg_info(scans)
    with pytest.raises(FrameError, match="more than 256 scans"):
        decode_jpeg(scans)
    comments = b"\xff\xd8" + _seg(0xFE, b"x") * 5000 + head[2:] + b"\xff\xd9"
    with pytest.raises(FrameError, match="more than 4096 marker segments"):
        jpeg_info(comments)
    img = np.random.default_rng(0).integers(0, 255, (64, 64, 3), np.uint8)
    ok, prog = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])
    assert jpeg_info(prog.tobytes())["progressive"] and decode_jpeg(prog.tobytes()).shape == (64, 64, 3)


def test_entropy_check_across_read_windows():
    """The entropy-data check reads a scan in windows (64 KiB, doubling): a 700 KB scan with restart markers is
    checked whole - its RST count, and an RST out of order far past the first window."""
    img = np.random.default_rng(1).integers(0, 255, (512, 640, 3), np.uint8)
    data = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95, cv2.IMWRITE_JPEG_RST_INTERVAL, 8])[1].tobytes()
    assert len(data) > 4 * 65536
    info = jpeg_info(data)
    mcus = (640 // 16) * (512 // 16)
    assert info["restarts"] == -(-mcus // 8) - 1
    bad = bytearray(data)
    late = data.index(b"\xff\xd3", 3 * 65536)  # an RST3 in the fourth window: make it RST5
    bad[late + 1] = 0xD5
    with pytest.raises(FrameError, match="restart markers out of order"):
        jpeg_info(bytes(bad))
