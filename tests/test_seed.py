"""seed: outlier removal, initial Gaussians, and the 3DGS PLY layout."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from pipelines.io.ply import (
    SH_C0,
    GaussianPly,
    gaussian_attribute_names,
    read_gaussian_ply,
    rgb_to_sh_dc,
    write_gaussian_ply,
)
from scattercli.main import cli
from tests.conftest import assert_clean_failure

EXPECTED_NAMES = (
    ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    + [f"f_rest_{i}" for i in range(45)]
    + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
)


def invoke(*args):
    return CliRunner().invoke(cli, [str(a) for a in args], catch_exceptions=False)


def random_gaussians(n: int, seed: int = 0) -> GaussianPly:
    rng = np.random.default_rng(seed)
    return GaussianPly(
        means=rng.normal(size=(n, 3)).astype(np.float32),
        normals=rng.normal(size=(n, 3)).astype(np.float32),
        sh_dc=rng.normal(size=(n, 3)).astype(np.float32),
        sh_rest=rng.normal(size=(n, 15, 3)).astype(np.float32),
        opacity_logits=rng.normal(size=n).astype(np.float32),
        log_scales=rng.normal(size=(n, 3)).astype(np.float32),
        quats=rng.normal(size=(n, 4)).astype(np.float32),
    )


def test_ply_layout_names_order_and_binary_format(tmp_path):
    from plyfile import PlyData

    path = write_gaussian_ply(tmp_path / "g.ply", random_gaussians(17))
    assert gaussian_attribute_names() == EXPECTED_NAMES
    ply = PlyData.read(str(path))
    assert [e.name for e in ply.elements] == ["vertex"]
    props = ply["vertex"].properties
    assert [p.name for p in props] == EXPECTED_NAMES
    assert {p.val_dtype for p in props} == {"f4"}
    assert not ply.text and ply.byte_order == "<"
    header = path.read_bytes().split(b"end_header")[0].decode()
    assert "format binary_little_endian 1.0" in header and "element vertex 17" in header


def test_ply_values_round_trip_and_sh_are_channel_major(tmp_path):
    from plyfile import PlyData

    g = random_gaussians(9, seed=3)
    path = write_gaussian_ply(tmp_path / "g.ply", g)
    back = read_gaussian_ply(path)
    for field in ("means", "normals", "sh_dc", "sh_rest", "opacity_logits", "log_scales", "quats"):
        np.testing.assert_array_equal(getattr(back, field), getattr(g, field), err_msg=field)
    v = PlyData.read(str(path))["vertex"]
    # f_rest_0..14 are red's 15 coefficients, f_rest_15..29 green's, f_rest_30..44 blue's.
    np.testing.assert_array_equal(v["f_rest_1"], g.sh_rest[:, 1, 0])
    np.testing.assert_array_equal(v["f_rest_15"], g.sh_rest[:, 0, 1])
    np.testing.assert_array_equal(v["f_rest_44"], g.sh_rest[:, 14, 2])


def test_ply_is_readable_by_open3d(tmp_path):
    import open3d as o3d

    g = random_gaussians(25, seed=5)
    path = write_gaussian_ply(tmp_path / "g.ply", g)
    cloud = o3d.io.read_point_cloud(str(path))
    np.testing.assert_allclose(np.asarray(cloud.points), g.means, rtol=0, atol=1e-6)


def test_ply_reader_rejects_non_gaussian_files(tmp_path):
    from pipelines.common.errors import UserError

    bad = tmp_path / "points.ply"
    bad.write_text("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
                   "property float z\nend_header\n0 0 0\n")
    with pytest.raises(UserError, match="missing f_dc_0"):
        read_gaussian_ply(bad)
    with pytest.raises(UserError, match="not a readable PLY"):
        (tmp_path / "junk.ply").write_bytes(b"\x00junk")
        read_gaussian_ply(tmp_path / "junk.ply")


def test_rgb_sh_convention():
    # 3DGS: colour = 0.5 + C0 * f_dc, so mid-grey is zero and white is 0.5 / C0.
    np.testing.assert_allclose(rgb_to_sh_dc(np.array([0.5, 1.0, 0.0])), [0.0, 0.5 / SH_C0, -0.5 / SH_C0])


def test_initial_gaussians_follow_3dgs_recipe():
    from pipelines.seed import initial_gaussians

    # A unit grid: every point's 3 nearest neighbours are at distance 1 (interior points).
    xyz = np.stack(np.meshgrid(np.arange(5.0), np.arange(5.0), np.arange(5.0), indexing="ij"), -1).reshape(-1, 3)
    rgb = np.full_like(xyz, 0.25)
    g = initial_gaussians(xyz, rgb, np.zeros_like(xyz), sh_degree=3)
    interior = np.all((xyz > 0) & (xyz < 4), axis=1)
    np.testing.assert_allclose(g.log_scales[interior], 0.0, atol=1e-6)  # log(1)
    np.testing.assert_allclose(1 / (1 + np.exp(-g.opacity_logits)), 0.1, rtol=1e-6)
    np.testing.assert_allclose(g.sh_dc * SH_C0 + 0.5, 0.25, atol=1e-6)
    assert g.sh_rest.shape == (125, 15, 3) and not g.sh_rest.any()
    np.testing.assert_array_equal(g.quats, np.tile([1, 0, 0, 0], (125, 1)))


def test_seed_stage_removes_outliers_and_writes_both_files(synthetic_pinhole, tmp_path):
    import open3d as o3d
    import pycolmap

    # Import the synthetic model, then plant far-away outliers among its points.
    work = tmp_path / "work"
    model = tmp_path / "model"
    rec = pycolmap.Reconstruction(str(synthetic_pinhole["bin"]))
    n_true = rec.num_points3D()
    for k in range(5):
        rec.add_point3D(np.array([80.0 + k, -60.0, 90.0]), pycolmap.Track(), np.array([255, 0, 0], np.uint8))
    # The planted points have empty tracks, hence --min-track-length 0 below.
    model.mkdir()
    rec.write_binary(str(model))
    assert invoke("calibrate", synthetic_pinhole["images"], "-o", work, "--colmap", model).exit_code == 0
    result = invoke("seed", work, "--min-track-length", "0")
    assert result.exit_code == 0, result.output
    manifest = json.loads((work / "seed" / "manifest.json").read_text())
    stats = manifest["extra"]["points"]
    assert stats["input"] == n_true + 5
    assert stats["removed_outliers"] >= 5
    cloud = o3d.io.read_point_cloud(str(work / "seed" / "points.ply"))
    pts = np.asarray(cloud.points)
    assert len(pts) == stats["kept"] and np.abs(pts).max() < 50
    assert cloud.has_normals() and cloud.has_colors()
    g = read_gaussian_ply(work / "seed" / "gaussians_init.ply")
    assert len(g) == stats["kept"]
    assert f"kept {stats['kept']}" in result.output and f"removed {stats['removed_outliers']}" in result.output
    # Unchanged → skipped; voxel down-sampling → re-run with fewer points.
    assert "up to date" in invoke("seed", work, "--min-track-length", "0").output
    voxel = invoke("seed", work, "--min-track-length", "0", "--voxel-size", "0.2")
    assert voxel.exit_code == 0
    assert len(read_gaussian_ply(work / "seed" / "gaussians_init.ply")) < stats["kept"]


def test_seed_without_calibrate_fails_cleanly(tmp_path):
    work = tmp_path / "work"
    work.mkdir()
    assert_clean_failure(invoke("seed", work), "calibrate", "scatter-recon calibrate", work=work)


def test_seed_rejects_bad_options(synthetic_pinhole, tmp_path):
    work = tmp_path / "work"
    assert invoke("calibrate", synthetic_pinhole["images"], "-o", work, "--colmap", synthetic_pinhole["bin"]).exit_code == 0
    assert_clean_failure(invoke("seed", work, "--std-ratio", "-1"), "--std-ratio")
    assert not (work / "seed").exists()
