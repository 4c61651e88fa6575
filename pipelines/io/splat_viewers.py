"""What third-party Gaussian-splat viewers read beside a 3DGS PLY (SuperSplat, PlayCanvas, the reference
viewers): the cameras in the reference implementation's ``cameras.json`` layout, and for a model with a
medium a ``clean_scene.json`` that says how the PLY shows the scene without the medium.

Checked against the format documentation (no viewer was run here): PlayCanvas's "PLY format" page for
the splat properties SuperSplat reads (x y z, scale_0..2 as logs, rot_0..3 as w x y z, opacity as a logit,
f_dc_0..2 and f_rest_0..44, channel-major; other properties such as nx ny nz are ignored), and SuperSplat's
"Import and Export" page, which imports COLMAP and INRIA (``cameras.json``) camera poses as keyframes.

A medium model's Gaussians carry the clean colours c_i (SPEC §1): its clean image is their ordinary 3DGS
composite plus T_N times the colour of what lies beyond (the sky). So a viewer that draws the PLY over that
background colour shows the clean scene; ``clean_scene.json`` records the colour and the SH degree reached.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..common.atomic import write_json


def camera_records(views) -> list[dict]:
    """One record per view in the reference implementation's layout: ``position`` the camera centre,
    ``rotation`` the camera-to-world rotation (rows), focal lengths in pixels (OpenCV axes)."""
    records = []
    for k, view in enumerate(views):
        c2w = np.linalg.inv(np.asarray(view.cam_from_world, dtype=np.float64))
        K = np.asarray(view.K, dtype=np.float64)
        records.append({"id": k, "img_name": Path(view.name).stem, "width": int(view.width),
                        "height": int(view.height), "position": c2w[:3, 3].tolist(),
                        "rotation": c2w[:3, :3].tolist(), "fy": float(K[1, 1]), "fx": float(K[0, 0])})
    return records


def write_cameras_json(path: Path, views) -> Path:
    return write_json(path, camera_records(views))


def world_up(views) -> np.ndarray:
    """The mean up direction of the cameras (−y of each, OpenCV axes), unit length."""
    ups = [-np.linalg.inv(np.asarray(v.cam_from_world, dtype=np.float64))[:3, 1] for v in views]
    up = np.mean(ups, axis=0) if ups else np.array([0.0, -1.0, 0.0])
    return up / max(float(np.linalg.norm(up)), 1e-12)


def write_clean_scene(path: Path, ply_name: str, background: np.ndarray, sh_degree: int, views) -> Path:
    sky = np.clip(np.asarray(background, dtype=np.float64).reshape(3), 0.0, 1.0)
    rgb8 = [int(round(255 * c)) for c in sky]
    return write_json(path, {
        "ply": ply_name,
        "colours": "clean (the medium removed): draw the PLY over background_rgb",
        "background_rgb": sky.tolist(),
        "background_hex": "#{:02x}{:02x}{:02x}".format(*rgb8),
        "sh_degree": int(sh_degree),
        "up": world_up(views).tolist(),
        "axes": "COLMAP world; cameras in cameras.json",
        "checked_against": ["PlayCanvas PLY format documentation (SuperSplat)",
                            "SuperSplat Import and Export documentation (INRIA cameras.json)"],
    })
