"""RAW photos in (issue 42): rawpy's linear decode, the sRGB-encoded copy SfM reads, a RAW folder through
calibrate, and unreadable files. The sample is public (tests/data/raw/README.md): a real RW2 container whose
pixel data is a placeholder, so its picture is meaningless but LibRaw's decode of it is deterministic."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from scattercli.main import cli
from tests.conftest import assert_clean_failure

SAMPLE = Path(__file__).parent / "data" / "raw" / "exiftool_Panasonic.rw2"


@pytest.fixture(scope="module")
def linear() -> np.ndarray:
    from pipelines.io.raw import read_linear

    return read_linear(SAMPLE)


def test_decode_is_rawpys_linear_output_with_the_camera_white_balance(linear):
    import rawpy

    with rawpy.imread(str(SAMPLE)) as raw:
        counts = raw.postprocess(gamma=(1, 1), no_auto_bright=True, use_camera_wb=True, output_bps=16)
        assert list(raw.camera_whitebalance[:3]) == [570.0, 263.0, 438.0]  # the camera's own, not daylight's
    with rawpy.imread(str(SAMPLE)) as raw:
        tone_mapped = raw.postprocess(output_bps=16)  # LibRaw's default: BT.709 curve, auto brightness
    assert linear.dtype == np.float32 and linear.shape == counts.shape == (2754, 3664, 3)
    np.testing.assert_array_equal(linear, counts.astype(np.float32) / np.float32(65535))
    assert 0.2 < float((linear > 0).mean()) and float(linear.max()) == 1.0  # a picture with values, not zeros
    assert not np.array_equal(counts, tone_mapped)  # what was asked for is not the default processing


def test_the_copy_sfm_reads_is_the_srgb_encoding_of_the_linear_decode(linear, tmp_path):
    import cv2

    from pipelines.io.encoding import srgb_decode, srgb_encode, to_uint8
    from pipelines.scene.captures import DevelopConfig, develop_raw

    photos = tmp_path / "raw"
    photos.mkdir()
    shutil.copy(SAMPLE, photos / "P1000001.RW2")
    out = develop_raw(DevelopConfig(raw_dir=photos, work=tmp_path / "work"))
    png = cv2.imread(str(out / "P1000001.png"), cv2.IMREAD_UNCHANGED)
    assert png.dtype == np.uint8
    rgb = png[:, :, ::-1]
    np.testing.assert_array_equal(rgb, to_uint8(linear, "srgb"))
    # each code is the nearest 8-bit value to the curve: within half a code of 255 · encode(linear)
    assert (np.abs(srgb_encode(linear.astype(np.float64)) * 255 - rgb) <= 0.5 + 1e-6).all()
    # and training's decode of it comes back to the linear value within one code's width of light
    assert np.abs(srgb_decode(rgb / 255.0) - linear).max() < 0.01
    # mid-grey linear 0.2 is code 124 in sRGB, not 51: the copy is encoded, not linear
    assert to_uint8(np.array([0.2]), "srgb")[0] == 124


def test_a_folder_of_raw_files_is_developed_for_calibrate(tmp_path):
    # Three copies of the sample: calibrate develops them into WORK/developed/ and runs SfM on the PNGs,
    # which fails there, on the meaningless picture, with the usual one-line error naming that folder.
    photos = tmp_path / "raw"
    photos.mkdir()
    for i in range(3):
        shutil.copy(SAMPLE, photos / f"P100000{i}.RW2")
    work = tmp_path / "work"
    result = CliRunner().invoke(cli, ["calibrate", str(photos), "-o", str(work), "--max-features", "256",
                                      "--max-image-size", "400", "--no-second-pass"], catch_exceptions=False)
    assert sorted(p.name for p in (work / "developed").glob("*.png")) == [f"P100000{i}.png" for i in range(3)]
    assert (work / "developed" / "manifest.json").is_file()
    if result.exit_code == 0:  # should SfM ever make something of it, the report says where the photos came from
        import json

        assert json.loads((work / "calibrate" / "report.json").read_text())["raw"]["encoding"] == "srgb"
    else:
        assert_clean_failure(result, str(work / "developed"))


def test_an_unreadable_raw_file_is_a_one_line_error_naming_it(tmp_path):
    photos = tmp_path / "raw"
    photos.mkdir()
    (photos / "A_broken.nef").write_bytes(b"not a raw file" * 100)  # sorted first: fails before any decode
    for i in range(2):
        shutil.copy(SAMPLE, photos / f"P100000{i}.RW2")
    result = CliRunner().invoke(cli, ["calibrate", str(photos), "-o", str(tmp_path / "work")],
                                catch_exceptions=False)
    assert_clean_failure(result, "A_broken.nef", "cannot be decoded as a camera RAW file")
