"""Smooth camera paths for rendering: an orbit fitted to the photos' cameras, and a path through them.

Conventions as in ``scene.colmap``: poses are world-to-camera 4×4 matrices (x_cam = R · x_world + t),
camera axes are OpenCV's (x right, y down, z forward), so a camera's viewing direction in the world is
the third row of R and its "up" is minus the second row.

Generated views take the intrinsics and image size of the first input view and carry ``image_id = -1``
(they are not images of the model); they are named ``orbit_00000``, … and ``interp_00000``, ….
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Sequence

import numpy as np

from .colmap import View

# Relative tolerances for the degenerate cases (all well above float64 rounding, well below real layouts).
_COLLINEAR_TOL = 1e-6  # second singular value of the centred centres / first: below it, a line
_AXES_TOL = 1e-6  # condition of the nearest-point-to-axes system: below it, the axes are ~parallel
_PLANAR_RIGHT_TOL = 0.05  # middle eigenvalue of the mean right-vector outer product (trace 1)


# --------------------------------------------------------------------------------------------- helpers


def _check(views: Sequence[View], n_frames: int) -> list[View]:
    views = list(views)
    if not views:
        raise ValueError("a camera path needs at least one view")
    if int(n_frames) != n_frames or n_frames < 1:
        raise ValueError(f"n_frames must be a positive integer, got {n_frames!r}")
    return views


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v / n if n > 0 else v


def _rotations(views: Sequence[View]) -> np.ndarray:
    return np.stack([np.asarray(v.cam_from_world, dtype=np.float64)[:3, :3] for v in views])


def _centers(views: Sequence[View]) -> np.ndarray:
    return np.stack([np.asarray(v.center, dtype=np.float64) for v in views])


def _pose(R: np.ndarray, center: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ center
    return T


def _make_view(template: View, name: str, R: np.ndarray, center: np.ndarray) -> View:
    return View(
        name=name,
        image_id=-1,
        K=np.array(template.K, dtype=np.float64, copy=True),
        cam_from_world=_pose(R, center),
        width=int(template.width),
        height=int(template.height),
    )


def _any_perpendicular(d: np.ndarray) -> np.ndarray:
    helper = np.eye(3)[int(np.argmin(np.abs(d)))]
    return _unit(np.cross(d, helper))


def up_vector(views: Sequence[View]) -> np.ndarray:
    """World "up" of the input cameras: unit vector, pointing the way of the mean of their −y axes.

    For photos taken without roll every camera's right axis (x) is horizontal, so up is the direction
    perpendicular to all of them: the least eigenvector of the mean of x xᵀ, signed to agree with the mean
    −y axis. This is exact whatever the cameras' pitch. When the right axes do not span a plane (they are
    all nearly parallel) it falls back to the mean −y axis with its component along the common right axis
    removed.
    """
    R = _rotations(views)
    rights, downs = R[:, 0, :], R[:, 1, :]
    mean_up = -downs.mean(axis=0)
    if np.linalg.norm(mean_up) < 1e-12:  # cameras with opposite up vectors: nothing sensible to agree with
        mean_up = -downs[0]
    M = rights.T @ rights / len(rights)
    evals, evecs = np.linalg.eigh(M)  # ascending
    if evals[1] > _PLANAR_RIGHT_TOL:
        up = evecs[:, 0]
        return up if up @ mean_up >= 0 else -up
    dominant = evecs[:, 2]
    up = mean_up - (mean_up @ dominant) * dominant
    return _unit(up) if np.linalg.norm(up) > 1e-12 else _any_perpendicular(dominant)


def look_at_target(views: Sequence[View]) -> np.ndarray:
    """The point nearest, in least squares, to all the cameras' optical axes.

    Falls back to the centroid of the centres moved along the mean viewing direction (by the spread of the
    centres, or 1 unit when they coincide) when the axes are close to parallel.
    """
    R = _rotations(views)
    centers = _centers(views)
    dirs = R[:, 2, :]
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for c, d in zip(centers, dirs):
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ c
    evals = np.linalg.eigvalsh(A)
    if len(views) >= 2 and evals[0] > _AXES_TOL * max(evals[-1], 1e-300):
        return np.linalg.solve(A, b)
    centroid = centers.mean(axis=0)
    spread = float(np.linalg.norm(centers - centroid, axis=1).max())
    mean_dir = _unit(dirs.mean(axis=0))
    if np.linalg.norm(mean_dir) == 0:
        mean_dir = dirs[0]
    return centroid + mean_dir * (spread if spread > 0 else 1.0)


def look_at(center: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """World-to-camera rotation of a camera at ``center`` looking at ``target`` with no roll about ``up``."""
    z = _unit(np.asarray(target, dtype=np.float64) - center)
    if np.linalg.norm(z) == 0:
        raise ValueError("camera centre coincides with its target")
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:  # looking straight along up: any roll is as good as another
        x = np.cross(z, _any_perpendicular(z))
    x = _unit(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])


# ----------------------------------------------------------------------------------------------- orbit


def fit_circle(centers: np.ndarray, up: np.ndarray) -> tuple[np.ndarray, float, np.ndarray, np.ndarray]:
    """(circle centre, radius, e1, e2): a circle fitted to 3-D points; e1, e2 span its plane, e1 × e2 · up ≥ 0.

    Plane by SVD of the centred points, circle by the algebraic (Kasa) least-squares fit in that plane.
    Nearly collinear points: the plane holds their line and is as close to horizontal (⊥ up) as it can be,
    the circle is centred on their mean with their mean distance from it as radius.
    """
    centers = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
    mean = centers.mean(axis=0)
    X = centers - mean
    if len(centers) >= 2:
        _, s, Vt = np.linalg.svd(X, full_matrices=False)
        s = np.concatenate([s, np.zeros(3 - len(s))])
    else:
        s, Vt = np.zeros(3), np.eye(3)
    planar = len(centers) >= 3 and s[0] > 0 and s[1] > _COLLINEAR_TOL * s[0]
    if planar:
        e1, e2 = Vt[0], Vt[1]
        normal = np.cross(e1, e2)
        if normal @ up < 0:
            e2 = -e2
        uv = np.stack([X @ e1, X @ e2], axis=1)
        A = np.column_stack([2.0 * uv, np.ones(len(uv))])
        rhs = (uv**2).sum(axis=1)
        (a, b, c), *_ = np.linalg.lstsq(A, rhs, rcond=None)
        radius = math.sqrt(max(c + a * a + b * b, 0.0))
        return mean + a * e1 + b * e2, radius, e1, e2
    # Collinear (or a single point / coincident points).
    if s[0] > 0:
        line = Vt[0]
        normal = up - (up @ line) * line
        normal = _unit(normal) if np.linalg.norm(normal) > 1e-9 else _any_perpendicular(line)
    else:
        normal = _unit(up)
    e1 = _any_perpendicular(normal) if s[0] == 0 else Vt[0] - (Vt[0] @ normal) * normal
    e1 = _unit(e1)
    e2 = np.cross(normal, e1)
    radius = float(np.linalg.norm(X, axis=1).mean())
    return mean, radius, e1, e2


def _travel_sense(centers: np.ndarray, circle_center: np.ndarray, e1: np.ndarray, e2: np.ndarray) -> float:
    """+1 when the cameras, in their given order, go the way of e1 → e2 around the circle, −1 otherwise."""
    X = centers - circle_center
    angles = np.arctan2(X @ e2, X @ e1)
    steps = np.angle(np.exp(1j * np.diff(angles)))  # each step wrapped into (−π, π]
    total = float(steps.sum()) if len(steps) else 0.0
    return -1.0 if total < 0 else 1.0


def orbit_path(views: Sequence[View], n_frames: int) -> list[View]:
    """``n_frames`` cameras evenly spaced on a circle fitted to the input cameras' centres.

    Every camera looks at :func:`look_at_target` of the inputs with up = :func:`up_vector` of the inputs.
    The path starts at the first input camera's angle on the circle, runs once round in the sense in which
    the inputs are ordered (counter-clockwise seen from above when undecided) and does not repeat the start.
    """
    views = _check(views, n_frames)
    centers = _centers(views)
    up = up_vector(views)
    target = look_at_target(views)
    circle_center, radius, e1, e2 = fit_circle(centers, up)
    if radius <= 1e-12:
        # All the cameras at one point: orbit the target at their distance from it, around up.
        offset = centers[0] - target
        horiz = offset - (offset @ up) * up
        circle_center = target + (offset @ up) * up
        radius = float(np.linalg.norm(horiz))
        if radius <= 1e-12:
            radius = max(float(np.linalg.norm(offset)), 1.0)
            horiz = _any_perpendicular(up)
        e1 = _unit(horiz)
        e2 = np.cross(up, e1)
    sense = _travel_sense(centers, circle_center, e1, e2)
    X0 = centers[0] - circle_center
    theta0 = math.atan2(float(X0 @ e2), float(X0 @ e1))
    out = []
    for k in range(int(n_frames)):
        theta = theta0 + sense * 2.0 * math.pi * k / n_frames
        c = circle_center + radius * (math.cos(theta) * e1 + math.sin(theta) * e2)
        out.append(_make_view(views[0], f"orbit_{k:05d}", look_at(c, target, up), c))
    return out


# ---------------------------------------------------------------------------------------------- interp


def pose_curve(views: Sequence[View]):
    """(knots [N], evaluate): the interpolating pose curve through ``views`` in order.

    ``evaluate(s)`` for parameters ``s`` [M] in [0, knots[-1]] returns (R [M, 3, 3] world-to-camera
    rotations, centres [M, 3]); at ``s = knots[i]`` it gives view i's pose. The parameter is cumulative chord
    length between centres, each segment given at least 5 % of the mean chord so that keyframes at one
    place (pure rotations) still get a share of the frames. Centres follow a natural cubic spline; rotations
    are slerped between consecutive keyframes.
    """
    from scipy.interpolate import CubicSpline
    from scipy.spatial.transform import Rotation, Slerp

    views = list(views)
    if not views:
        raise ValueError("a camera path needs at least one view")
    centers = _centers(views)
    Rs = _rotations(views)
    if len(views) == 1:
        knots = np.zeros(1)

        def evaluate_single(s):
            s = np.atleast_1d(np.asarray(s, dtype=np.float64))
            return np.repeat(Rs, len(s), axis=0), np.repeat(centers, len(s), axis=0)

        return knots, evaluate_single
    chords = np.linalg.norm(np.diff(centers, axis=0), axis=1)
    mean_chord = float(chords.mean())
    floor = 0.05 * mean_chord if mean_chord > 0 else 1.0
    knots = np.concatenate([[0.0], np.cumsum(np.maximum(chords, floor))])
    spline = CubicSpline(knots, centers, axis=0, bc_type="natural")
    slerp = Slerp(knots, Rotation.from_matrix(Rs))

    def evaluate(s):
        s = np.clip(np.atleast_1d(np.asarray(s, dtype=np.float64)), knots[0], knots[-1])
        R = slerp(s).as_matrix()
        c = spline(s)
        # Exactly the keyframe where a parameter falls on a knot (the spline and slerp are exact to rounding).
        hit = np.searchsorted(knots, s)
        hit = np.minimum(hit, len(knots) - 1)
        on = knots[hit] == s
        R[on] = Rs[hit[on]]
        c[on] = centers[hit[on]]
        return R, c

    return knots, evaluate


def interp_path(views: Sequence[View], n_frames: int) -> list[View]:
    """``n_frames`` cameras along the smooth path through ``views`` in the given order.

    Frames are evenly spaced in the path parameter of :func:`pose_curve`, from the first view (frame 0) to
    the last (frame n−1; with ``n_frames == 1`` only the first). One input view gives n copies of its pose.
    """
    views = _check(views, n_frames)
    if len(views) == 1:  # the pose itself, bit for bit (not rebuilt from R and centre)
        T = np.eye(4)
        T[:3, :4] = np.asarray(views[0].cam_from_world, dtype=np.float64)[:3, :4]
        return [
            replace(_make_view(views[0], f"interp_{k:05d}", T[:3, :3], views[0].center), cam_from_world=T.copy())
            for k in range(int(n_frames))
        ]
    knots, evaluate = pose_curve(views)
    s = np.linspace(knots[0], knots[-1], int(n_frames)) if n_frames > 1 else knots[:1]
    Rs, cs = evaluate(s)
    return [_make_view(views[0], f"interp_{k:05d}", Rs[k], cs[k]) for k in range(int(n_frames))]
