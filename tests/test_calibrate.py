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
from pipelines.scene.colmap import centre_alignment_errors
from tests.conftest import assert_clean_failure, centre_alignment_error, need_shared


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
    assert report["models"]["first_pass"] == [25]  # one model, nothing left for a second pass
    assert report["overlay"]["masked"] is False
    assert report["mean_reprojection_error_px"] < 1.0
    reference = centres(need_shared("beer", "sparse", "0"))
    radius = colmap_io.scene_normalization(np.array(list(reference.values())))["radius"]
    errors = centre_alignment_errors(centres(work / "calibrate" / "sparse"), reference, radius)
    rms = float(np.sqrt(np.mean(errors**2)))
    # The reference was solved from all 71 frames; a 25-frame chain drifts a little at its ends.
    # Measured over repeated runs: RMS 0.44-0.53 %, worst camera 0.84-1.55 % of the scene radius.
    assert rms < 0.01, f"camera centres differ by {rms:.2%} (RMS) of the scene radius"
    assert errors.max() < 0.02, f"worst camera centre is off by {errors.max():.2%} of the scene radius"


def test_real_video_with_a_burnt_in_timestamp_stays_one_model(beer_subset, tmp_path):
    # 12 frames of the beer walk-around with a dive-camera timestamp stamped into the top-left corner of
    # every frame (the seconds advance 3 a frame): the defaults find it, keep SIFT off it and register
    # every frame in one model, as on the clean frames.
    import cv2

    stamped = tmp_path / "stamped"
    stamped.mkdir()
    consecutive = [p for p in sorted(beer_subset.iterdir()) if p.name >= "0053"][:12]  # 0053 ... 0064
    for i, path in enumerate(consecutive):
        image = cv2.imread(str(path))
        text = f"2026-08-14  10:21:{(7 + 3 * i) % 60:02d}"
        for colour, thickness in (((0, 0, 0), 4), ((255, 255, 255), 1)):
            cv2.putText(image, text, (16, 48), cv2.FONT_HERSHEY_SIMPLEX, 1.2, colour, thickness, cv2.LINE_AA)
        cv2.imwrite(str(stamped / path.name), image, [cv2.IMWRITE_JPEG_QUALITY, 95])
    work = tmp_path / "work"
    result = invoke("calibrate", stamped, "-o", work)
    assert result.exit_code == 0, result.output
    report = json.loads((work / "calibrate" / "report.json").read_text())
    assert report["registered"] == report["total"] == 12
    assert max(report["models"].get("second_pass") or report["models"]["first_pass"]) == 12
    found = report["overlay"]
    assert found["masked"] is True and "overlay" in result.output
    # The region is the stamp's corner: top left, a few per cent of the frame.
    (x0, y0, x1, y1), = found["regions"]
    assert x0 < 20 and y0 < 30 and 360 < x1 < 540 and y1 < 90 and found["fraction"] < 0.06
    mask = cv2.imread(str(work / "calibrate" / found["mask_file"]), cv2.IMREAD_GRAYSCALE)
    assert mask.shape == (960, 540) and (mask[y0:y1, x0:x1] == 0).all() and (mask == 0).sum() == (x1 - x0) * (y1 - y0)
    assert not (work / "calibrate" / ".overlay_masks").exists()
    reference = centres(need_shared("beer", "sparse", "0"))
    radius = colmap_io.scene_normalization(np.array(list(reference.values())))["radius"]
    errors = centre_alignment_errors(centres(work / "calibrate" / "sparse"), reference, radius)
    assert float(np.sqrt(np.mean(errors**2))) < 0.01 and errors.max() < 0.02


def test_second_pass_plan_gives_more_features_to_what_did_not_register_and_its_best_neighbours():
    from pipelines.scene.sfm import NEIGHBOURS_PER_IMAGE, SECOND_PASS_FEATURES, plan_second_pass

    names = [f"{i:02d}.jpg" for i in range(12)]
    # 00-09 registered; 10 matches 9, 8 and 7 well; 11 shares 3 raw matches with anything at most.
    raw = {(names[i], names[i + 1]): 400 for i in range(9)}
    raw |= {(names[7], names[10]): 60, (names[8], names[10]): 90, (names[9], names[10]): 200,
            (names[10], names[11]): 3, (names[2], names[10]): 1}
    left_out = {n: 3000 for n in names} | {names[8]: 0}  # 08 had fewer features than the cap: none stored unused
    plan = plan_second_pass(names, names[10:], left_out, raw, have_model=True, budget_s=30.0)
    assert plan.tried == [names[10]]  # 11 cannot be helped: 3 raw matches at most
    # Its registered neighbours by raw matches (02, with one match, is no neighbour), at most five.
    assert plan.neighbours == [names[7], names[8], names[9]] and NEIGHBOURS_PER_IMAGE >= 3
    assert plan.permissive == [names[8]]  # below the cap: the store has no more of the same SIFT
    assert plan.more_features == [names[7], names[9], names[10]]
    assert plan.record()["features"] == SECOND_PASS_FEATURES and plan.skipped is None
    # Nothing reachable at all: the pass is skipped, and the reason says so.
    lone = plan_second_pass(names, [names[11]], left_out, raw, have_model=True, budget_s=30.0)
    assert lone.tried == [] and lone.skipped.startswith("skipped: none of the 1 image(s)")
    # No model at all: every image is worth one more try.
    none = plan_second_pass(names, names, left_out, {}, have_model=False, budget_s=30.0)
    assert none.tried == names and none.skipped is None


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
    # 28 numbered frames: auto matches them as a sequence (window + loop closure), not every pair;
    # fog at this density is neither cast nor low-contrast enough to be enhanced.
    assert report["matcher"]["used"] == "sequential" and "numeric run" in report["matcher"]["reason"]
    assert report["matcher"]["pairs"] < 28 * 27 // 2 and report["matcher"]["loop_closure_pairs"] > 0
    assert report["enhance"]["applied"] == ["none"] and report["sift"]["profile"] == "default"
    assert set(report["registered_in_pass"].values()) == {1}
    from pipelines.calibrate import MAX_FEATURES

    assert report["sift"]["max_num_features"] == MAX_FEATURES


def _signal_calibrate(images: Path, work: Path, sig: int):
    """Start calibrate in a subprocess, send ``sig`` once SIFT has begun writing its staging database."""
    import os
    import subprocess
    import sys
    import signal
    import time

    # A Ctrl-C from a terminal: the child starts with SIGINT's default action even when this test run was
    # started as a background job (where the shell sets SIGINT to ignored and every child inherits it;
    # calibrate then cannot hear SIGINT and runs to the end, as it did in two suite runs started so).
    proc = subprocess.Popen([sys.executable, "-m", "scattercli.main", "calibrate", str(images), "-o", str(work)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.time() + 60
    while time.time() < deadline and not list(work.glob(".calibrate.staging-*/database.db")):
        time.sleep(0.02)
    assert list(work.glob(".calibrate.staging-*")), "calibrate never started writing"
    running = proc.poll() is None
    os.kill(proc.pid, sig)
    _, stderr = proc.communicate(timeout=60)
    assert running, "calibrate had already ended when the signal was sent"
    return proc.returncode, stderr.decode(errors="replace")


def test_killed_calibrate_leaves_no_done_manifest_and_reruns(synthetic_radial, tmp_path):
    import signal

    work = tmp_path / "work"
    _signal_calibrate(synthetic_radial["images"], work, signal.SIGKILL)  # no warning, no clean-up
    assert not (work / "calibrate" / "manifest.json").exists()
    result = invoke("calibrate", synthetic_radial["images"], "-o", work)
    assert result.exit_code == 0, result.output
    assert json.loads((work / "calibrate" / "manifest.json").read_text())["status"] == "done"
    assert not list(work.glob(".calibrate.staging-*")), "the killed run's staging folder was not cleaned up"


# ------------------------------------------------------------------------- murky water, sequences


@pytest.fixture(scope="module")
def murky(tmp_path_factory) -> Path:
    """A small underwater scene so attenuated (mean transmission about 0.1) that plain SIFT finds too little."""
    from pipelines.synthesize import SynthConfig
    from pipelines.synthesize import run as synth

    out = tmp_path_factory.mktemp("murky") / "scene"
    synth(SynthConfig(out=out, preset="underwater", views=20, size=(320, 240), beta_d=(0.7, 0.35, 0.29),
                      beta_b=(0.7, 0.35, 0.29), noise_std=0.01, gt="test"))
    return out


def test_enhance_auto_registers_murky_views_that_plain_sift_cannot(murky, tmp_path):
    import subprocess
    import sys

    plain = tmp_path / "plain"
    # Plain pycolmap: no enhancement, default SIFT, one pass.
    invoke("calibrate", murky / "images", "-o", plain, "--enhance", "none", "--no-second-pass", "--min-registered",
           "0.01")
    plain_report = plain / "calibrate" / "report.json"
    plain_registered = json.loads(plain_report.read_text())["registered"] if plain_report.exists() else 0
    # The default (--enhance auto), twice, each run its own process as a user's two commands are (COLMAP
    # keeps per-thread random state inside a process, so only separate processes repeat exactly).
    runs = [tmp_path / "one", tmp_path / "two"]
    for work in runs:
        subprocess.run([sys.executable, "-m", "scattercli.main", "-q", "calibrate", str(murky / "images"), "-o",
                        str(work), "--camera-model", "PINHOLE"], check=True)
    auto = runs[0]
    report = json.loads((auto / "calibrate" / "report.json").read_text())
    assert report["registered"] > plain_registered
    assert report["registered"] == report["total"] == 20
    # The choice and its evidence are recorded: a strong blue-green cast and a narrow lightness span.
    assert report["enhance"]["method"] == "auto" and report["enhance"]["applied"] == ["wb+clahe"]
    first = report["enhance"]["per_image"]["0000.png"]
    assert first["steps"] == ["wb", "clahe"] and first["cast"] > 0.4 and first["contrast"] < 0.3
    assert report["sift"]["profile"] == "low-contrast" and report["guided_matching"] is True
    truth = centres(murky / "sparse" / "0")
    radius = colmap_io.scene_normalization(np.array(list(truth.values())))["radius"]
    errors = centre_alignment_errors(centres(auto / "calibrate" / "sparse"), truth, radius)
    assert errors.max() < 0.02, f"worst camera centre is off by {errors.max():.2%} of the scene radius"
    # Training gets the original pixels: the undistorted PINHOLE images equal the photos, not the enhanced copies.
    from pipelines.io.images import read_image
    from pipelines.scene.enhance import apply

    original = read_image(murky / "images" / "0000.png").astype(int)
    undistorted = read_image(auto / "calibrate" / "images" / "0000.png").astype(int)
    enhanced = apply(original.astype(np.uint8), first["steps"], report["enhance"]["wb_gains"]).astype(int)
    assert np.abs(undistorted - original).mean() < 1.0
    assert np.abs(enhanced - original).mean() > 20.0
    assert not list((auto / "calibrate").rglob(".enhanced"))
    # Same photos, same command: the same poses and cameras, to the last bit.
    models = [colmap_io.read_model(work / "calibrate" / "sparse") for work in runs]
    poses = {im.name: colmap_io.cam_from_world(im) for im in models[0].images.values()}
    for image in models[1].images.values():
        np.testing.assert_array_equal(colmap_io.cam_from_world(image), poses[image.name])
    np.testing.assert_array_equal(*(np.array([c.params for c in m.cameras.values()]) for m in models))
    assert report["determinism"]["reproducible"] is True
    assert report["determinism"]["matcher_threads"] == report["determinism"]["mapper_threads"] == 1


def test_only_fast_matches_and_maps_on_more_than_one_thread():
    """Threaded matching and mapping are what made two runs of the same photos differ: one thread each by
    default, the configured count with --fast."""
    import pycolmap

    from pipelines.scene import sfm

    for fast, threads in ((False, 1), (True, 3)):
        opts = sfm.SfmOptions(images=Path("."), num_threads=3, fast=fast)
        assert sfm.match_options(opts, pycolmap.Device.cpu, guided=True).num_threads == threads
        mapping = sfm.mapping_options(opts, pycolmap.Device.cpu)
        assert (mapping.num_threads, mapping.mapper.num_threads) == (threads, -1 if fast else 1)


def test_second_pass_registers_what_the_first_could_not(murky, tmp_path):
    # Without enhancement the first pass builds no model at all; the permissive second pass (lower SIFT
    # peak threshold, domain-size pooling, affine shape, guided matching) registers every view.
    work = tmp_path / "work"
    result = invoke("calibrate", murky / "images", "-o", work, "--enhance", "none")
    assert result.exit_code == 0, result.output
    report = json.loads((work / "calibrate" / "report.json").read_text())
    assert report["registered"] == 20
    assert set(report["registered_in_pass"].values()) == {2} and len(report["registered_in_pass"]) == 20
    assert report["second_pass"] == "tried 20 image(s) with 0 registered neighbours, registered 20"
    # The first extraction was below the cap (a few dozen keypoints): so permissive SIFT, not more features.
    assert report["second_pass_detail"]["permissive_sift"] == 20 and report["second_pass_detail"]["more_features"] == 0
    assert "second_pass" in report["timings_s"]
    truth = centres(murky / "sparse" / "0")
    radius = colmap_io.scene_normalization(np.array(list(truth.values())))["radius"]
    assert centre_alignment_error(centres(work / "calibrate" / "sparse"), truth, radius) < 0.02


def test_matcher_auto_sequential_on_numbered_frames_exhaustive_on_unordered(tmp_path):
    scene = Path(__file__).resolve().parents[1] / "sample_data" / "fog"
    truth = centres(scene / "sparse" / "0")
    radius = colmap_io.scene_normalization(np.array(list(truth.values())))["radius"]
    # The same 28 photos under shuffled names with no numbers, e.g. "tide-kelp.png".
    words = ["reef", "kelp", "tide", "silt", "drift", "coral", "shoal", "brine"]
    rng = np.random.default_rng(3)
    shuffled = tmp_path / "unordered"
    shuffled.mkdir()
    renamed = {}
    for name, k in zip(sorted(truth), rng.permutation(len(truth))):
        renamed[name] = f"{words[k % 8]}-{words[k // 8]}.png"
        shutil.copy2(scene / "images" / name, shuffled / renamed[name])
    work = tmp_path / "work"
    result = invoke("calibrate", shuffled, "-o", work)
    assert result.exit_code == 0, result.output
    report = json.loads((work / "calibrate" / "report.json").read_text())
    assert report["matcher"]["used"] == "exhaustive" and "no order" in report["matcher"]["reason"]
    assert report["matcher"]["pairs"] == 28 * 27 // 2
    assert report["registered"] == 28
    got = {name: centres(work / "calibrate" / "sparse")[renamed[name]] for name in truth}
    assert centre_alignment_error(got, truth, radius) < 0.01



def test_ctrl_c_cancels_pycolmap_and_leaves_no_stage(synthetic_radial, tmp_path):
    import signal

    work = tmp_path / "work"
    code, stderr = _signal_calibrate(synthetic_radial["images"], work, signal.SIGINT)
    assert code == 130 and "interrupted" in stderr, (code, stderr)
    assert "Traceback" not in stderr
    assert not (work / "calibrate").exists()
    assert not list(work.glob(".calibrate.staging-*")), "the interrupted run left its staging folder"

