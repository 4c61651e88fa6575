"""Stage `seed`: the SfM points, cleaned with open3d, and the initial Gaussians built from them.

Writes ``WORK/seed/``: ``points.ply`` (cleaned points with colours and normals), ``gaussians_init.ply``
(3DGS layout, see ``pipelines.io.ply``), ``manifest.json``.

Initial Gaussians follow the 3DGS recipe: colour from the point colour (degree-0 SH, higher bands zero),
opacity 0.1 (stored as a logit), isotropic scale = mean distance to the 3 nearest neighbours (stored as a
log), identity rotation.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .common.console import console, info
from .common.errors import UserError
from .common.stage import StageContext, require_done, run_stage
from .io import encoding as encodings
from .io.ply import write_gaussian_ply
from .model.gaussians import initial_gaussians
from .scene import colmap as colmap_io
from .scene.dataset import SCENE_RECORD, read_encoding



@dataclass
class SeedConfig:
    work: Path
    nb_neighbors: int = 20  # statistical outlier removal: neighbours considered
    std_ratio: float = 2.0  # ... and the distance threshold in standard deviations
    voxel_size: float = 0.0  # 0: no down-sampling; otherwise in units of the scene radius
    sh_degree: int = 3  # f_rest_* written for this degree (zeros)
    min_track_length: int = 2
    force: bool = False


def run(cfg: SeedConfig) -> Path:
    work = Path(cfg.work)
    calib = work / "calibrate"
    require_done(calib, "calibrate")
    if cfg.nb_neighbors < 1:
        raise UserError(f"--nb-neighbors must be at least 1, got {cfg.nb_neighbors}")
    if cfg.std_ratio <= 0:
        raise UserError(f"--std-ratio must be positive, got {cfg.std_ratio}")
    if cfg.voxel_size < 0:
        raise UserError(f"--voxel-size must be ≥ 0, got {cfg.voxel_size}")
    if not 0 <= cfg.sh_degree <= 3:
        raise UserError(f"--sh-degree must be 0..3, got {cfg.sh_degree}")

    def body(ctx: StageContext) -> None:
        encoding, _ = read_encoding(calib)
        xyz, rgb, centers, radius = load_sfm_points(calib / "sparse", cfg.min_track_length, encoding)
        with ctx.timed("clean"):
            cloud, stats = clean_points(xyz, rgb, centers, radius, cfg)
        import open3d as o3d

        if not o3d.io.write_point_cloud(str(ctx.staging / "points.ply"), cloud, write_ascii=False):
            raise UserError("open3d could not write the point cloud", ctx.staging / "points.ply")
        with ctx.timed("gaussians"):
            g = initial_gaussians(
                np.asarray(cloud.points), np.asarray(cloud.colors), np.asarray(cloud.normals), cfg.sh_degree
            )
            write_gaussian_ply(ctx.staging / "gaussians_init.ply", g)
        ctx.outputs.update({"points": "points.ply", "gaussians": "gaussians_init.ply"})
        ctx.extra["points"] = stats
        console.print(
            f"seed: {stats['input']} SfM points → kept {stats['kept']}, removed {stats['removed_outliers']} "
            f"outliers" + (f", {stats['removed_by_voxel']} merged by voxel down-sampling" if cfg.voxel_size else "")
        )

    inputs = {"sparse": calib / "sparse"} | ({"record": calib / SCENE_RECORD} if (calib / SCENE_RECORD).is_file() else {})
    out = run_stage(work / "seed", "seed", inputs, cfg, body, force=cfg.force)
    info(f"seed: outputs in {out} (points.ply, gaussians_init.ply)")
    return out


def load_sfm_points(sparse_dir: Path, min_track_length: int = 2, encoding: str = "linear"):
    """(xyz [N,3], rgb [N,3] in [0,1] linear light under ``encoding``, camera centres [M,3], scene radius) from
    a COLMAP model."""
    rec = colmap_io.read_model(sparse_dir)
    pts = [p for p in rec.points3D.values() if p.track.length() >= min_track_length]
    if len(pts) < 4:
        raise UserError(f"only {len(pts)} SfM points with track length ≥ {min_track_length}; too few to seed", sparse_dir)
    xyz = np.array([p.xyz for p in pts], dtype=np.float64)
    rgb = encodings.decode_8bit(np.array([p.color for p in pts]), encoding)
    centers = np.array(list(colmap_io.camera_centers(rec).values()))
    radius = colmap_io.scene_normalization(centers)["radius"]
    return xyz, rgb, centers, radius


def clean_points(xyz, rgb, centers, radius, cfg: SeedConfig):
    """Statistical outlier removal, optional voxel down-sampling, normals oriented toward the cameras."""
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    cloud.colors = o3d.utility.Vector3dVector(np.clip(rgb, 0, 1))
    n_in = len(cloud.points)
    nb = min(cfg.nb_neighbors, max(1, n_in - 1))
    cloud, _ = cloud.remove_statistical_outlier(nb_neighbors=nb, std_ratio=cfg.std_ratio)
    n_clean = len(cloud.points)
    if cfg.voxel_size > 0:
        cloud = cloud.voxel_down_sample(cfg.voxel_size * radius)
    n_out = len(cloud.points)
    if n_out < 4:
        raise UserError(f"only {n_out} points left after cleaning; loosen --std-ratio or --voxel-size")
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=min(30, n_out - 1)))
    # Each normal points to the side its nearest camera is on (a surface is seen from its front).
    pts = np.asarray(cloud.points)
    normals = np.asarray(cloud.normals)
    from scipy.spatial import cKDTree

    nearest = centers[cKDTree(centers).query(pts)[1]]
    flip = ((nearest - pts) * normals).sum(1) < 0
    normals[flip] *= -1
    cloud.normals = o3d.utility.Vector3dVector(normals)
    stats = {"input": n_in, "removed_outliers": n_in - n_clean, "removed_by_voxel": n_clean - n_out, "kept": n_out}
    return cloud, stats


