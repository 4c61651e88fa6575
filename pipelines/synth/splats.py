"""A workspace rendered from known Gaussians: the quickest synthetic scene, for tests and benchmarks.

Random Gaussians in a box, ``n_views`` cameras on a ring around it looking at the centre, images rendered
with this project's rasterizer. Written straight into a workspace, with no SfM: WORK/calibrate holds the
images and a PINHOLE COLMAP text model of the true poses (no points), WORK/seed the 3DGS initialisation
from noisy copies of the true centres and colours; both manifests say "done" and name this generator.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

GENERATOR = "pipelines.synth.splats"


def _look_at(center: np.ndarray, target: np.ndarray) -> np.ndarray:
    """[4, 4] world-to-camera (OpenCV axes: x right, y down, z forward) for a camera at ``center``."""
    forward = target - center
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, np.array([0.0, 0.0, 1.0]))
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    rot = np.stack([right, down, forward])  # rows: camera axes in world coordinates
    mat = np.eye(4)
    mat[:3, :3] = rot
    mat[:3, 3] = -rot @ center
    return mat


def splat_workspace(work: Path, *, n_views: int = 16, width: int = 64, height: int = 48, n_gaussians: int = 200,
                    seed: int = 0, backend: str = "auto") -> Path:
    """Write WORK/calibrate (images + PINHOLE model + manifest) and WORK/seed (init PLY + manifest)."""
    import cv2
    from scipy.spatial.transform import Rotation

    from ..common.atomic import write_json
    from ..raster import Camera, GaussianParams, rasterize
    from ..model.gaussians import initial_gaussians

    rng = np.random.default_rng(seed)
    means = rng.uniform(-0.8, 0.8, (n_gaussians, 3))
    colours = rng.uniform(0.1, 0.9, (n_gaussians, 3))
    gt = GaussianParams(
        means=torch.tensor(means, dtype=torch.float32),
        quats=torch.tensor(rng.standard_normal((n_gaussians, 4)), dtype=torch.float32),
        scales=torch.tensor(rng.uniform(0.04, 0.12, (n_gaussians, 3)), dtype=torch.float32),
        opacities=torch.full((n_gaussians,), 0.8),
    )
    fx = fy = 0.9 * width
    K = np.array([[fx, 0, width / 2], [0, fy, height / 2], [0, 0, 1.0]])
    calib = work / "calibrate"
    (calib / "images").mkdir(parents=True, exist_ok=True)
    (calib / "sparse").mkdir(parents=True, exist_ok=True)
    lines = []
    for i in range(n_views):
        angle = 2 * np.pi * i / n_views
        center = np.array([3.0 * np.cos(angle), 3.0 * np.sin(angle), 0.8 + 0.4 * np.sin(3 * angle)])
        w2c = _look_at(center, np.zeros(3))
        cam = Camera(viewmat=torch.tensor(w2c, dtype=torch.float32), K=torch.tensor(K, dtype=torch.float32),
                     width=width, height=height)
        with torch.no_grad():
            rgb = rasterize(gt, cam, torch.tensor(colours, dtype=torch.float32), backend=backend).colors
        image = (rgb.clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8)
        name = f"view_{i:03d}.png"
        cv2.imwrite(str(calib / "images" / name), image[:, :, ::-1])
        qx, qy, qz, qw = Rotation.from_matrix(w2c[:3, :3]).as_quat()
        tx, ty, tz = w2c[:3, 3]
        lines += [f"{i + 1} {qw:.17g} {qx:.17g} {qy:.17g} {qz:.17g} {tx:.17g} {ty:.17g} {tz:.17g} 1 {name}", ""]
    (calib / "sparse" / "cameras.txt").write_text(f"1 PINHOLE {width} {height} {fx:.17g} {fy:.17g} "
                                                  f"{width / 2:.17g} {height / 2:.17g}\n")
    (calib / "sparse" / "images.txt").write_text("\n".join(lines) + "\n")
    (calib / "sparse" / "points3D.txt").write_text("")
    write_json(calib / "manifest.json", {"stage": "calibrate", "status": "done", "generator": GENERATOR})
    write_json(calib / "metadata.json", {"encoding": "linear", "encoding_from": GENERATOR})  # rendered values as they are

    from ..io.ply import write_gaussian_ply

    init_xyz = means + rng.normal(0, 0.02, means.shape)
    init_rgb = np.clip(colours + rng.normal(0, 0.1, colours.shape), 0, 1)
    write_gaussian_ply(work / "seed" / "gaussians_init.ply",
                       initial_gaussians(init_xyz, init_rgb, np.zeros_like(init_xyz), sh_degree=3))
    write_json(work / "seed" / "manifest.json", {"stage": "seed", "status": "done", "generator": GENERATOR})
    return work
