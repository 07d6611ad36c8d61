"""The ``jpeg_max_upscale`` speed switch: a JPEG decodes at a reduced DCT scale that its fit then upscales by at
most that much (default 1: never, full detail); validated in profiles, recorded in the dataset and the manifest."""
import json

import cv2
import numpy as np
import pytest

from jobs.cli import main as cli_main
from mobilewam.frames import decode_compressed, decode_jpeg, decode_size, reduced_hw
from pipeline.bags.profiles import ProfileError, load_profile
from pipeline.bags.sample import write_sample_bag
from pipeline.manifest import load_manifest
from tests.unit.test_bags_fixes import arx_profile
from tests.unit.test_frames import jpeg, scene


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b) ** 2))
    return 10 * np.log10(255.0 ** 2 / mse)


def test_decode_sizes_for_each_max_upscale():
    # 480x640 stretched into a 384x320 slot: rows need 384 of 480, so only full size covers them without upscaling
    assert reduced_hw((480, 640), decode_size((480, 640), (384, 320))) == (480, 640)
    assert reduced_hw((480, 640), decode_size((480, 640), (384, 320), max_upscale=2)) == (240, 320)
    assert reduced_hw((480, 640), decode_size((480, 640), (384, 320), max_upscale=8)) == (60, 80)
    assert reduced_hw((480, 640), decode_size((480, 640), (120, 160))) == (120, 160)  # 1/4 covers it anyway
    with pytest.raises(ValueError, match="max_upscale must be >= 1"):
        decode_size((480, 640), (384, 320), max_upscale=0.5)


def test_reduced_decode_is_the_half_scale_decode_fitted_and_close_to_full_detail():
    img = scene(3, (120, 160))
    data = jpeg(img)
    full = decode_compressed(data, out_hw=(96, 80))
    fast = decode_compressed(data, out_hw=(96, 80), max_upscale=2)
    half = decode_jpeg(data, min_hw=(60, 80))
    assert half.shape == (60, 80, 3)
    assert np.array_equal(fast, cv2.resize(half, (80, 96), interpolation=cv2.INTER_LINEAR))
    assert not np.array_equal(fast, full)  # the reduced decode really was taken
    assert psnr(fast, full) > 30  # smooth images lose little (38 dB on the 480x640 benchmark frames)
    assert np.array_equal(decode_compressed(data, out_hw=(96, 80), max_upscale=1), full)


@pytest.mark.parametrize("value", [0.5, 9, "fast"])
def test_profile_refuses_bad_values_in_one_line(tmp_path, value):
    prof = arx_profile(tmp_path, "bad", lambda raw: raw["cameras"]["head"].update(jpeg_max_upscale=value))
    with pytest.raises(ProfileError, match="jpeg_max_upscale") as e:
        load_profile(prof)
    assert "cameras.head" in str(e.value) and "\n" not in str(e.value)


def test_switch_is_recorded_in_dataset_and_manifest_and_default_stays_unrecorded(tmp_path):
    bag = write_sample_bag(str(tmp_path / "s.bag"), "ros1", duration_s=2.0, image_hw=(64, 96))
    out = {}
    for name, m in (("exact", None), ("fast", 2)):
        edit = (lambda raw, m=m: raw["cameras"]["head"].update(jpeg_max_upscale=m)) if m else None
        prof = arx_profile(tmp_path, name, edit)
        assert cli_main(["data", "convert-bags", bag, "--robot", prof, "--out", str(tmp_path / name), "--quiet",
                         "--image-hw", "32x64"]) == 0
        with open(tmp_path / name / "dataset.json") as f:
            cams = json.load(f)["profile"]["cameras"]
        cam_reports = load_manifest(str(tmp_path / name))["episodes"][0]["report"]["alignment"]["cameras"]
        out[name] = (cams, {c: r["image"] for c, r in cam_reports.items()})
    cams, img = out["exact"]
    assert "jpeg_max_upscale" not in cams["head"]  # datasets begun before the switch still resume
    assert img["head"]["decoded_hw"] == [32, 48] and img["head"]["jpeg_max_upscale"] == 1.0  # 1/2 covers 32x32
    cams, img = out["fast"]
    assert cams["head"]["jpeg_max_upscale"] == 2.0 and "jpeg_max_upscale" not in cams["wrist"]
    assert img["head"]["decoded_hw"] == [16, 24] and img["wrist"]["decoded_hw"] == [32, 48]
