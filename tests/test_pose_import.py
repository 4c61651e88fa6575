"""Poses in and out (issue 42): LLFF poses_bounds.npy and nerfstudio transforms.json round trips against the
true poses of a `synth` scene, the points triangulated with the poses fixed, and bad files."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from scattercli.main import cli
from tests.conftest import assert_clean_failure

W, H = 160, 120  # large enough for SIFT to find tracks to triangulate


def invoke(*args):
    return CliRunner().invoke(cli, [str(a) for a in args], catch_exceptions=False)


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    from pipelines.synthesize import SynthConfig
    from pipelines.synthesize import run as synth

    root = tmp_path_factory.mktemp("poses")
    return synth(SynthConfig(out=root / "scene", preset="fog", views=10, size=(W, H), num_points=300, gt="test"))


def truth(scene: Path):
    from pipelines.scene import colmap as colmap_io
    from pipelines.scene import pose_import

    return pose_import.from_reconstruction(colmap_io.read_model(scene / "sparse" / "0"))


def assert_same_cameras(got, want, tol=1e-6):
    assert [i.name for i in got] == [i.name for i in want]
    for a, b in zip(got, want):
        assert (a.model, a.width, a.height) == (b.model, b.width, b.height), a.name
        np.testing.assert_allclose(a.params, b.params, atol=tol, rtol=0, err_msg=a.name)
        np.testing.assert_allclose(a.cam_from_world, b.cam_from_world, atol=tol, rtol=0, err_msg=a.name)


def calibrated(work: Path):
    from pipelines.scene import colmap as colmap_io
    from pipelines.scene import pose_import

    return pose_import.from_reconstruction(colmap_io.read_model(work / "calibrate" / "sparse"))


# ----------------------------------------------------------------------------------- conventions


def test_llff_axes_are_down_right_backwards_and_transforms_axes_opengl(tmp_path):
    from pipelines.scene import pose_import

    # A camera at (1, 2, 3) looking along world +x, image down = world −z: OpenCV axes as world vectors
    # x = (0, −1, 0)... (right-handed: x = y × z).
    z = np.array([1.0, 0, 0])
    y = np.array([0, 0, -1.0])
    x = np.cross(y, z)
    rotation = np.stack([x, y, z], axis=1)
    centre = np.array([1.0, 2.0, 3.0])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = rotation.T, -rotation.T @ centre
    image = pose_import.PosedImage("a.png", "PINHOLE", 40, 30, (50.0, 50.0, 20.0, 15.0), T)
    path = pose_import.write_llff(tmp_path / "poses_bounds.npy", [image])
    row = np.load(path)[0]
    m = row[:15].reshape(3, 5)
    np.testing.assert_allclose(m[:, 0], y)  # down
    np.testing.assert_allclose(m[:, 1], x)  # right
    np.testing.assert_allclose(m[:, 2], -z)  # backwards
    np.testing.assert_allclose(m[:, 3], centre)
    np.testing.assert_allclose(m[:, 4], [30, 40, 50])
    doc = pose_import.transforms_document([image], {"a.png": "images/a.png"})
    c2w = np.array(doc["frames"][0]["transform_matrix"])
    np.testing.assert_allclose(c2w[:3, 0], x)  # right
    np.testing.assert_allclose(c2w[:3, 1], -y)  # up
    np.testing.assert_allclose(c2w[:3, 2], -z)  # backwards
    np.testing.assert_allclose(c2w[:3, 3], centre)


def test_transforms_intrinsics_from_camera_angle_and_per_frame_keys(tmp_path):
    import cv2

    from pipelines.scene import pose_import

    folder = tmp_path / "images"
    folder.mkdir()
    for name in ("r_0.png", "r_1.png"):
        cv2.imwrite(str(folder / name), np.zeros((30, 40, 3), np.uint8))
    doc = {"camera_angle_x": 2 * math.atan(0.5),  # fl_x = 0.5 w / tan(angle / 2) = w = 40
           "frames": [{"file_path": "./train/r_0", "transform_matrix": np.eye(4).tolist()},
                      {"file_path": "train/r_1.png", "transform_matrix": np.eye(4).tolist(),
                       "fl_x": 30.0, "fl_y": 31.0, "cx": 19.0, "cy": 14.0, "k1": 0.1, "p2": 0.01}]}
    (tmp_path / "transforms.json").write_text(json.dumps(doc))
    images, record = pose_import.read_transforms(tmp_path / "transforms.json", folder, ["r_0.png", "r_1.png"])
    assert [i.name for i in images] == ["r_0.png", "r_1.png"] and record["images_without_pose"] == []
    assert images[0].model == "PINHOLE" and images[0].params == pytest.approx((40, 40, 20, 15))
    assert images[1].model == "OPENCV" and images[1].params == pytest.approx((30, 31, 19, 14, 0.1, 0, 0, 0.01))
    # the identity in OpenGL axes is a camera looking down world −z with world +y up: OpenCV y, z flip
    np.testing.assert_allclose(images[0].cam_from_world[:3, :3], np.diag([1.0, -1.0, -1.0]))


# ----------------------------------------------------------------------------------- round trips


def test_llff_round_trip_through_calibrate_gives_the_true_cameras(scene, tmp_path):
    from pipelines.scene import pose_import

    want = truth(scene)
    poses = pose_import.write_llff(tmp_path / "poses_bounds.npy", want)
    work = tmp_path / "work"
    result = invoke("calibrate", scene / "images", "-o", work, "--llff", poses)
    assert result.exit_code == 0, result.output
    assert_same_cameras(calibrated(work), want)
    report = json.loads((work / "calibrate" / "report.json").read_text())
    assert report["registered"] == report["total"] == 10
    assert report["poses"]["format"] == "llff" and report["poses"]["intrinsics_scale"] == [1.0]
    # the seed stage's points, triangulated with the poses fixed, reproject within a pixel
    assert report["num_points3D"] > 50 and report["mean_reprojection_error_px"] < 1.0
    assert sorted(p.name for p in (work / "calibrate" / "images").iterdir()) == [i.name for i in want]


def test_llff_poses_made_for_larger_images_are_scaled_to_the_folder(scene, tmp_path):
    # LLFF's images_4/: hwf is for the full-size photos, the folder holds them at a quarter (here a half).
    from pipelines.scene import pose_import

    want = truth(scene)
    big = [pose_import.PosedImage(i.name, i.model, 2 * i.width, 2 * i.height, tuple(2 * p for p in i.params),
                                  i.cam_from_world) for i in want]
    poses = pose_import.write_llff(tmp_path / "poses_bounds.npy", big)
    names = [i.name for i in want]
    got, record = pose_import.read_llff(poses, scene / "images", names)
    assert record["intrinsics_scale"] == [0.5]
    assert_same_cameras(got, want)


def test_transforms_round_trip_through_calibrate_gives_the_true_cameras(scene, tmp_path):
    from pipelines.scene import pose_import

    want = truth(scene)
    path = pose_import.write_transforms(tmp_path / "transforms.json", want,
                                        {i.name: f"images/{i.name}" for i in want})
    work = tmp_path / "work"
    result = invoke("calibrate", scene / "images", "-o", work, "--transforms", path)
    assert result.exit_code == 0, result.output
    assert_same_cameras(calibrated(work), want)
    report = json.loads((work / "calibrate" / "report.json").read_text())
    assert report["poses"]["format"] == "nerfstudio" and report["num_points3D"] > 50


def test_distorted_transforms_are_undistorted_with_the_poses_kept(scene, tmp_path):
    # An OPENCV camera goes through pycolmap's undistortion like a --colmap model: PINHOLE out, same poses.
    from pipelines.scene import pose_import

    want = truth(scene)
    distorted = [pose_import.PosedImage(i.name, "OPENCV", i.width, i.height, i.params + (0.01, 0.0, 0.0, 0.0),
                                        i.cam_from_world) for i in want]
    path = pose_import.write_transforms(tmp_path / "transforms.json", distorted, {i.name: i.name for i in want})
    got, _ = pose_import.read_transforms(path, scene / "images", [i.name for i in want])
    assert_same_cameras(got, distorted)
    work = tmp_path / "work"
    result = invoke("calibrate", scene / "images", "-o", work, "--transforms", path)
    assert result.exit_code == 0, result.output
    out = calibrated(work)
    assert {i.model for i in out} == {"PINHOLE"}
    for a, b in zip(out, want):
        np.testing.assert_allclose(a.cam_from_world, b.cam_from_world, atol=1e-6)


# ----------------------------------------------------------------------------------- bad input


def test_bad_pose_files_are_one_line_errors_naming_the_file(scene, tmp_path):
    from pipelines.scene import pose_import

    want = truth(scene)
    short = tmp_path / "short.npy"
    pose_import.write_llff(short, want[:4])
    result = invoke("calibrate", scene / "images", "-o", tmp_path / "w1", "--llff", short)
    assert_clean_failure(result, "short.npy", "4 poses for 10 images")
    wrong = tmp_path / "wrong.npy"
    np.save(wrong, np.zeros((10, 15)))
    assert_clean_failure(invoke("calibrate", scene / "images", "-o", tmp_path / "w2", "--llff", wrong),
                         "wrong.npy", "N×17")
    broken = tmp_path / "transforms.json"
    broken.write_text("{\"frames\": [{\"file_path\": \"images/nothing.png\", \"transform_matrix\": []}]}")
    assert_clean_failure(invoke("calibrate", scene / "images", "-o", tmp_path / "w3", "--transforms", broken),
                         "transforms.json", "nothing.png")
    both = invoke("calibrate", scene / "images", "-o", tmp_path / "w4", "--llff", short, "--transforms", broken)
    assert_clean_failure(both, "--llff and --transforms")


# ----------------------------------------------------------------------------------- render export


def test_a_run_exported_for_nerfstudio_reads_back_to_the_same_cameras(scene, tmp_path):
    from pipelines.calibrate import CalibrateConfig
    from pipelines.calibrate import run as calibrate
    from pipelines.model.strategy import DensifyConfig
    from pipelines.render import RenderConfig
    from pipelines.render import run as render
    from pipelines.scene import pose_import
    from pipelines.scene.dataset import test_indices
    from pipelines.seed import SeedConfig
    from pipelines.seed import run as seed
    from pipelines.train import TrainConfig
    from pipelines.train import run as train
    from tests.test_train import BACKEND

    work = tmp_path / "work"
    calibrate(CalibrateConfig(images=scene / "images", work=work, colmap=scene / "sparse" / "0"))
    seed(SeedConfig(work=work))
    train(TrainConfig(work=work, model="3dgs", max_steps=4, checkpoint_every=4, eval_every=0, log_every=2,
                      backend=BACKEND, densify=DensifyConfig(enabled=False)))
    out = render(RenderConfig(work=work, run_name="3dgs", path="none", backend=BACKEND, export_format="nerfstudio"))
    doc = json.loads((out / "transforms.json").read_text())
    # ply_file_path is read by nerfstudio with open3d as points and colours: the Gaussians' centres and
    # their degree-0 colours; the Gaussian PLY itself is named beside it
    import open3d as o3d

    from pipelines.io.ply import read_gaussian_ply, sh_dc_to_rgb

    assert doc["ply_file_path"] == "points3D.ply" and doc["gaussians_ply"] == "point_cloud.ply"
    gaussians = read_gaussian_ply(out / doc["gaussians_ply"])
    cloud = o3d.io.read_point_cloud(str(out / doc["ply_file_path"]))
    np.testing.assert_allclose(np.asarray(cloud.points), gaussians.means, atol=1e-6)
    np.testing.assert_allclose(np.asarray(cloud.colors), np.clip(sh_dc_to_rgb(gaussians.sh_dc), 0, 1), atol=0.5 / 255 + 1e-6)
    assert len(gaussians) > 0
    # file paths resolve from the file's folder to the calibrated images, as nerfstudio resolves them
    assert all((out / f["file_path"]).is_file() for f in doc["frames"])
    want = truth(scene)
    names = [i.name for i in want]
    held_out = {names[k] for k in test_indices(len(names))}
    assert {Path(p).name for p in doc["test_filenames"]} == held_out
    assert {Path(p).name for p in doc["train_filenames"]} == set(names) - held_out
    got, _ = pose_import.read_transforms(out / "transforms.json", work / "calibrate" / "images", names)
    assert_same_cameras(got, want)
