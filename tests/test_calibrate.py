"""calibrate: SfM on synthetic and real photos, COLMAP import, bad inputs, stage records."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from pipelines.scene import colmap as colmap_io
from scattercli.main import cli
from tests.conftest import assert_clean_failure, centre_alignment_error, centre_alignment_errors, need_shared


def invoke(*args: str):
    return CliRunner().invoke(cli, [str(a) for a in args], catch_exceptions=False)


def centres(sparse: Path) -> dict[str, np.ndarray]:
    return colmap_io.camera_centers(colmap_io.read_model(sparse))


# ------------------------------------------------------------------------------------------- SfM


def test_sfm_on_synthesized_dataset_recovers_every_pose(synthetic_radial, tmp_path):
    work = tmp_path / "work"
    result = invoke("calibrate", synthetic_radial["images"], "-o", work)
    assert result.exit_code == 0, result.output
    report = json.loads((work / "calibrate" / "report.json").read_text())
    assert report["registered"] == report["total"] == 8
    assert report["unregistered"] == []
    truth = centres(synthetic_radial["bin"])
    radius = colmap_io.scene_normalization(np.array(list(truth.values())))["radius"]
    assert centre_alignment_error(centres(work / "calibrate" / "sparse"), truth, radius) < 0.01
    # Undistorted output: PINHOLE cameras and one image file per registered view.
    rec = colmap_io.read_model(work / "calibrate" / "sparse")
    assert {c.model_name for c in rec.cameras.values()} == {"PINHOLE"}
    assert sorted(p.name for p in (work / "calibrate" / "images").iterdir()) == sorted(truth)
    assert "registered" in result.output and "8 / 8" in result.output


@pytest.fixture(scope="module")
def beer_subset(tmp_path_factory) -> Path:
    """25 consecutive frames of the beer walk-around (0053…0070, 0000…0006), downscaled to 540×960.

    The shipped beer model flips by ~170° between the visually adjacent frames 0013/0014, 0034/0035 and
    0052/0053 (a symmetric can on repetitive tiles), so it is only a valid reference inside one of its
    self-consistent stretches; this one wraps around the end of the loop.
    """
    import cv2

    source = need_shared("beer", "images")
    names = sorted(p.name for p in source.iterdir())
    chosen = names[53:] + names[:7]
    out = tmp_path_factory.mktemp("beer") / "images"
    out.mkdir()
    for name in chosen:
        # IGNORE_ORIENTATION: read the pixels as COLMAP does (it ignores EXIF rotation).
        image = cv2.imread(str(source / name), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
        image = cv2.resize(image, (540, 960), interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(out / name), image, [cv2.IMWRITE_JPEG_QUALITY, 95])
    return out


def test_sfm_on_real_beer_subset_matches_shipped_model(beer_subset, tmp_path):
    work = tmp_path / "work"
    result = invoke("calibrate", beer_subset, "-o", work)
    assert result.exit_code == 0, result.output
    report = json.loads((work / "calibrate" / "report.json").read_text())
    assert report["registered"] == report["total"] == 25
    assert report["mean_reprojection_error_px"] < 1.0
    reference = centres(need_shared("beer", "sparse", "0"))
    radius = colmap_io.scene_normalization(np.array(list(reference.values())))["radius"]
    errors = centre_alignment_errors(centres(work / "calibrate" / "sparse"), reference, radius)
    rms = float(np.sqrt(np.mean(errors**2)))
    # The reference was solved from all 71 frames; a 25-frame chain drifts a little at its ends.
    # Measured over repeated runs: RMS 0.44-0.53 %, worst camera 0.84-1.55 % of the scene radius.
    assert rms < 0.01, f"camera centres differ by {rms:.2%} (RMS) of the scene radius"
    assert errors.max() < 0.02, f"worst camera centre is off by {errors.max():.2%} of the scene radius"


# ---------------------------------------------------------------------------------------- import


@pytest.mark.parametrize("fmt", ["bin", "txt"])
def test_import_pinhole_model_reproduces_cameras_and_poses_exactly(synthetic_pinhole, tmp_path, fmt):
    work = tmp_path / "work"
    result = invoke("calibrate", synthetic_pinhole["images"], "-o", work, "--colmap", synthetic_pinhole[fmt])
    assert result.exit_code == 0, result.output
    truth = colmap_io.read_model(synthetic_pinhole["bin"])
    got = colmap_io.read_model(work / "calibrate" / "sparse")
    assert got.num_images() == truth.num_images()
    by_name = {im.name: im for im in got.images.values()}
    for image in truth.images.values():
        mine = by_name[image.name]
        # txt stores 17 significant digits, so the round trip is exact in float64 too.
        np.testing.assert_array_equal(colmap_io.cam_from_world(mine), colmap_io.cam_from_world(image))
        cam_t, cam_g = truth.cameras[image.camera_id], got.cameras[mine.camera_id]
        assert cam_g.model_name == "PINHOLE"
        np.testing.assert_array_equal(np.asarray(cam_g.params), np.asarray(cam_t.params))
        assert (cam_g.width, cam_g.height) == (cam_t.width, cam_t.height)
    report = json.loads((work / "calibrate" / "report.json").read_text())
    assert report["registered"] == truth.num_images()
    assert report["normalization"]["radius"] > 0


def test_import_distorted_model_undistorts_and_keeps_poses(synthetic_radial, tmp_path):
    work = tmp_path / "work"
    result = invoke("calibrate", synthetic_radial["images"], "-o", work, "--colmap", synthetic_radial["txt"])
    assert result.exit_code == 0, result.output
    truth = colmap_io.read_model(synthetic_radial["bin"])
    got = colmap_io.read_model(work / "calibrate" / "sparse")
    assert {c.model_name for c in got.cameras.values()} == {"PINHOLE"}
    by_name = {im.name: im for im in got.images.values()}
    for image in truth.images.values():
        np.testing.assert_allclose(colmap_io.cam_from_world(by_name[image.name]), colmap_io.cam_from_world(image),
                                   atol=1e-12)


def test_import_real_beer_model(tmp_path):
    images, sparse = need_shared("beer", "images"), need_shared("beer", "sparse", "0")
    work = tmp_path / "work"
    result = invoke("calibrate", images, "-o", work, "--colmap", sparse)
    assert result.exit_code == 0, result.output
    got = centres(work / "calibrate" / "sparse")
    want = centres(sparse)
    assert sorted(got) == sorted(want) and len(got) == 71
    for name in want:
        np.testing.assert_allclose(got[name], want[name], atol=1e-9)


# ------------------------------------------------------------------------------------ bad inputs


def test_missing_folder(tmp_path):
    work = tmp_path / "work"
    assert_clean_failure(invoke("calibrate", tmp_path / "nope", "-o", work), "nope", "not found", work=work)


def test_folder_without_images(tmp_path):
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "notes.txt").write_text("hello")
    work = tmp_path / "work"
    assert_clean_failure(invoke("calibrate", tmp_path / "empty", "-o", work), "empty", "no images", work=work)


def _copy_images(src: Path, dst: Path, count: int | None = None) -> Path:
    dst.mkdir(parents=True)
    for path in sorted(src.iterdir())[:count]:
        shutil.copy(path, dst / path.name)
    return dst


def test_corrupt_image_is_named_and_skip_bad_skips_it(synthetic_radial, tmp_path):
    images = _copy_images(synthetic_radial["images"], tmp_path / "images")
    (images / "zzz_broken.png").write_bytes(b"\x89PNG\r\n\x1a\n this is not really a png")
    work = tmp_path / "work"
    assert_clean_failure(invoke("calibrate", images, "-o", work), "zzz_broken.png", "--skip-bad", work=work)
    result = invoke("calibrate", images, "-o", work, "--skip-bad")
    assert result.exit_code == 0, result.output
    assert "zzz_broken.png" in result.output and "skipped" in result.output
    report = json.loads((work / "calibrate" / "report.json").read_text())
    assert report["skipped_unreadable"] == ["zzz_broken.png"]
    assert report["registered"] == 8


def test_truncated_jpeg_is_rejected(tmp_path):
    import cv2

    images = tmp_path / "images"
    images.mkdir()
    rng = np.random.default_rng(0)
    for i in range(3):
        ok, data = cv2.imencode(".jpg", rng.integers(0, 255, (64, 64, 3), dtype=np.uint8))
        (images / f"{i}.jpg").write_bytes(data.tobytes()[: (len(data) // 2 if i == 1 else None)])
    work = tmp_path / "work"
    assert_clean_failure(invoke("calibrate", images, "-o", work), "1.jpg", "corrupt", work=work)


def test_fewer_than_three_images(synthetic_radial, tmp_path):
    images = _copy_images(synthetic_radial["images"], tmp_path / "images", count=2)
    work = tmp_path / "work"
    assert_clean_failure(invoke("calibrate", images, "-o", work), "at least 3", work=work)


def test_too_few_registered(synthetic_radial, tmp_path):
    import cv2

    images = _copy_images(synthetic_radial["images"], tmp_path / "images")
    rng = np.random.default_rng(1)
    for i in range(4):  # pure noise: these never register
        cv2.imwrite(str(images / f"noise_{i}.png"), rng.integers(0, 255, (768, 1024, 3), dtype=np.uint8))
    work = tmp_path / "work"
    result = invoke("calibrate", images, "-o", work, "--min-registered", "0.9")
    assert_clean_failure(result, "8 of 12 images registered", "--min-registered", work=work)


def test_imported_model_missing_files(synthetic_pinhole, tmp_path):
    model = tmp_path / "model"
    shutil.copytree(synthetic_pinhole["bin"], model)
    (model / "points3D.bin").unlink()
    work = tmp_path / "work"
    result = invoke("calibrate", synthetic_pinhole["images"], "-o", work, "--colmap", model)
    assert_clean_failure(result, str(model), "missing points3D.bin", work=work)


def test_imported_model_unreadable(synthetic_pinhole, tmp_path):
    model = tmp_path / "model"
    shutil.copytree(synthetic_pinhole["bin"], model)
    (model / "images.bin").write_bytes(b"\x07" * 37)
    work = tmp_path / "work"
    result = invoke("calibrate", synthetic_pinhole["images"], "-o", work, "--colmap", model)
    assert_clean_failure(result, str(model), "unreadable", work=work)


def test_imported_model_names_missing_images(synthetic_pinhole, tmp_path):
    images = _copy_images(synthetic_pinhole["images"], tmp_path / "images", count=5)
    work = tmp_path / "work"
    result = invoke("calibrate", images, "-o", work, "--colmap", synthetic_pinhole["bin"])
    assert_clean_failure(result, "3 image(s) not in", work=work)


def test_debug_shows_traceback(tmp_path):
    result = CliRunner().invoke(cli, ["--debug", "calibrate", str(tmp_path / "nope"), "-o", str(tmp_path / "w")])
    assert result.exit_code != 0
    assert result.exception is not None and type(result.exception).__name__ == "UserError"


# --------------------------------------------------------------------------------- stage records


def _manifest(work: Path) -> dict:
    return json.loads((work / "calibrate" / "manifest.json").read_text())


def test_stage_skips_when_unchanged_and_reruns_on_change(synthetic_pinhole, tmp_path):
    images = _copy_images(synthetic_pinhole["images"], tmp_path / "images")
    work = tmp_path / "work"
    args = ["calibrate", images, "-o", work, "--colmap", synthetic_pinhole["bin"]]
    assert invoke(*args).exit_code == 0
    first = _manifest(work)
    assert first["status"] == "done" and first["inputs"]["images"]["sha256"]

    again = invoke(*args)
    assert again.exit_code == 0 and "up to date, skipped" in again.output
    assert _manifest(work)["started"] == first["started"] and _manifest(work)["wall_s"] == first["wall_s"]

    forced = invoke(*args, "--force")
    assert forced.exit_code == 0 and "skipped" not in forced.output
    assert _manifest(work)["config"] == first["config"]

    changed_config = invoke(*args, "--max-image-size", "800")
    assert changed_config.exit_code == 0 and "re-running" in changed_config.output
    assert _manifest(work)["config"]["max_image_size"] == 800

    name = sorted(images.iterdir())[0]
    data = bytearray(name.read_bytes())
    import cv2

    pixels = cv2.imread(str(name))
    pixels[0, 0] = 255 - pixels[0, 0]
    cv2.imwrite(str(name), pixels)
    changed_input = invoke(*args, "--max-image-size", "800")
    assert changed_input.exit_code == 0 and "re-running" in changed_input.output
    assert _manifest(work)["inputs"]["images"]["sha256"] != first["inputs"]["images"]["sha256"]
    assert bytes(data) != name.read_bytes()


def test_failed_rerun_keeps_previous_outputs(synthetic_pinhole, tmp_path):
    images = _copy_images(synthetic_pinhole["images"], tmp_path / "images")
    work = tmp_path / "work"
    assert invoke("calibrate", images, "-o", work, "--colmap", synthetic_pinhole["bin"]).exit_code == 0
    before = {p.relative_to(work): p.read_bytes() for p in (work / "calibrate").rglob("*") if p.is_file()}
    broken = tmp_path / "broken"
    broken.mkdir()
    result = invoke("calibrate", images, "-o", work, "--colmap", broken)
    assert result.exit_code == 2
    after = {p.relative_to(work): p.read_bytes() for p in (work / "calibrate").rglob("*") if p.is_file()}
    assert after == before
    assert not [p for p in work.iterdir() if ".staging-" in p.name]


# --------------------------------------------------------------------------- bundled sample data


def test_sfm_on_fog_sample_recovers_true_cameras(tmp_path):
    scene = Path(__file__).resolve().parents[1] / "sample_data" / "fog"
    work = tmp_path / "work"
    result = invoke("calibrate", scene / "images", "-o", work)
    assert result.exit_code == 0, result.output
    report = json.loads((work / "calibrate" / "report.json").read_text())
    assert report["registered"] >= 0.9 * report["total"] and report["total"] == 28
    truth = centres(scene / "sparse" / "0")
    radius = colmap_io.scene_normalization(np.array(list(truth.values())))["radius"]
    error = centre_alignment_error(centres(work / "calibrate" / "sparse"), truth, radius)
    assert error < 0.01, f"worst camera centre is off by {error:.2%} of the camera-centre radius"


def test_killed_calibrate_leaves_no_done_manifest_and_reruns(synthetic_radial, tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    work = tmp_path / "work"
    proc = subprocess.Popen([sys.executable, "-m", "scattercli.main", "calibrate", str(synthetic_radial["images"]),
                             "-o", str(work)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 60
    # Wait until SIFT has written its database inside the staging folder, then kill without warning.
    while time.time() < deadline and not list(work.glob(".calibrate.staging-*/database.db")):
        time.sleep(0.05)
    assert list(work.glob(".calibrate.staging-*")), "calibrate never started writing"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (work / "calibrate" / "manifest.json").exists()
    result = invoke("calibrate", synthetic_radial["images"], "-o", work)
    assert result.exit_code == 0, result.output
    assert json.loads((work / "calibrate" / "manifest.json").read_text())["status"] == "done"
    assert not list(work.glob(".calibrate.staging-*")), "the killed run's staging folder was not cleaned up"
