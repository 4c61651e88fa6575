"""Ground-truth SfM: surface points with exact tracks, written as a COLMAP text model.

A track lists every view in which the point is in frame and not occluded: the ray from the camera centre
to the point first hits the scene at the point itself, and the view's z-depth at the point's pixel agrees
with the point's own depth (which drops points on silhouettes, where the nearest pixel sees another surface).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..common import atomic
from .cameras import Camera, rotation_to_quaternion
from .scene import Scene, cast

VISIBILITY_TOL = 1e-4   # relative distance at which the first hit counts as the point itself
DEPTH_TOL = 0.01        # relative z-depth agreement with the view's depth map at the nearest pixel


@dataclass(frozen=True)
class TrackedPoint:
    xyz: np.ndarray                                   # [3] world
    color: tuple[int, int, int]                       # 0–255 (synthesize.photo_colours: the photos' mean)
    track: tuple[tuple[int, float, float], ...]       # (view index, u, v) in COLMAP pixel coordinates


def observe(scene: Scene, camera: Camera, depth: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Which of ``points`` [N, 3] ``camera`` sees; returns (visible [N] bool, uv [N, 2])."""
    uv, z = camera.project(points)
    inside = (z > 1e-6) & (uv[:, 0] >= 0) & (uv[:, 0] < camera.width) & (uv[:, 1] >= 0) & (uv[:, 1] < camera.height)
    visible = np.zeros(points.shape[0], bool)
    idx = np.nonzero(inside)[0]
    if idx.size == 0:
        return visible, uv
    offset = points[idx] - camera.center
    dist = np.linalg.norm(offset, axis=1)
    t_hit, _ = cast(scene, camera.center, offset / dist[:, None])
    unoccluded = np.abs(t_hit - dist) <= VISIBILITY_TOL * dist
    col = np.floor(uv[idx, 0]).astype(np.int64)
    row = np.floor(uv[idx, 1]).astype(np.int64)
    depth_ok = np.abs(depth[row, col] - z[idx]) <= DEPTH_TOL * z[idx]
    visible[idx] = unoccluded & depth_ok
    return visible, uv


def track_points(scene: Scene, cameras: list[Camera], depths: list[np.ndarray], cleans: list[np.ndarray],
                 rng: np.random.Generator, n_points: int, min_views: int = 2) -> list[TrackedPoint]:
    """Draw surface points uniformly by area and keep the first ``n_points`` seen by ≥ ``min_views`` views."""
    if n_points == 0:
        return []
    prims = [p for p in scene.primitives]
    areas = np.array([p.area() for p in prims])
    n_draw = 4 * n_points
    counts = rng.multinomial(n_draw, areas / areas.sum())
    points = np.concatenate([p.sample(rng, int(c)) for p, c in zip(prims, counts) if c > 0], axis=0)
    points = points[rng.permutation(points.shape[0])]
    seen = np.zeros((len(cameras), points.shape[0]), bool)
    uvs = np.zeros((len(cameras), points.shape[0], 2))
    for v, (cam, depth) in enumerate(zip(cameras, depths)):
        seen[v], uvs[v] = observe(scene, cam, depth, points)
    keep = np.nonzero(seen.sum(axis=0) >= min_views)[0][:n_points]
    out = []
    for i in keep:
        views = np.nonzero(seen[:, i])[0]
        first = views[0]
        u, v = uvs[first, i]
        rgb = cleans[first][int(np.floor(v)), int(np.floor(u))]
        color = tuple(int(c) for c in np.clip(np.round(rgb * 255), 0, 255))
        out.append(TrackedPoint(points[i], color, tuple((int(w), float(uvs[w, i, 0]), float(uvs[w, i, 1])) for w in views)))
    return out


def _f(x: float) -> str:
    return repr(float(x))  # shortest exact round-trip text: poses and pixels survive the text format


def write_model(sparse_dir: Path, cameras: list[Camera], points: list[TrackedPoint]) -> None:
    """cameras.txt (one PINHOLE camera, or one per distinct intrinsics: a real capture's undistorted views),
    images.txt (IDs from 1, in view order), points3D.txt."""
    sparse_dir = Path(sparse_dir)
    intrinsics: list[tuple] = []
    camera_of: list[int] = []
    for c in cameras:
        key = (c.width, c.height, c.fx, c.fy, c.cx, c.cy)
        if key not in intrinsics:
            intrinsics.append(key)
        camera_of.append(intrinsics.index(key) + 1)
    atomic.write_text(sparse_dir / "cameras.txt", "".join([
        "# Camera list with one line of data per camera:\n",
        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n",
        f"# Number of cameras: {len(intrinsics)}\n",
        *(f"{k} PINHOLE {w} {h} {_f(fx)} {_f(fy)} {_f(cx)} {_f(cy)}\n"
          for k, (w, h, fx, fy, cx, cy) in enumerate(intrinsics, start=1)),
    ]))
    per_image: list[list[str]] = [[] for _ in cameras]
    point_lines = []
    for pid, point in enumerate(points, start=1):
        track = []
        for view, u, v in point.track:
            track.append(f"{view + 1} {len(per_image[view])}")
            per_image[view].append(f"{_f(u)} {_f(v)} {pid}")
        x, y, z = point.xyz
        r, g, b = point.color
        point_lines.append(f"{pid} {_f(x)} {_f(y)} {_f(z)} {r} {g} {b} 0.0 {' '.join(track)}\n")
    mean_track = sum(len(p.track) for p in points) / max(len(points), 1)
    image_lines = [
        "# Image list with two lines of data per image:\n",
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n",
        "#   POINTS2D[] as (X, Y, POINT3D_ID)\n",
        f"# Number of images: {len(cameras)}, mean observations per image: "
        f"{sum(len(o) for o in per_image) / max(len(cameras), 1):.3f}\n",
    ]
    for i, cam in enumerate(cameras):
        q = rotation_to_quaternion(cam.R)
        image_lines.append(f"{i + 1} {' '.join(_f(c) for c in q)} {' '.join(_f(c) for c in cam.t)} {camera_of[i]} "
                           f"{cam.name}\n")
        image_lines.append(" ".join(per_image[i]) + "\n")
    atomic.write_text(sparse_dir / "images.txt", "".join(image_lines))
    atomic.write_text(sparse_dir / "points3D.txt", "".join([
        "# 3D point list with one line of data per point:\n",
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n",
        f"# Number of points: {len(points)}, mean track length: {mean_track:.3f}\n",
        *point_lines,
    ]))
